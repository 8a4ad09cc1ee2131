"""The run report (issue 8) on short synthetic runs: every figure is a non-blank PNG, index.html references
only files beside it, and the per-chunk retention record (and the stored signals) equal what a direct run's
state holds at the same steps."""

from __future__ import annotations

import json
from html.parser import HTMLParser
from pathlib import Path

import cv2
import numpy as np
import pyarrow.dataset as ds
import pytest
import torch

from ghost_pipe.datasets.synthetic import write_scene
from ghost_pipe.io.run_folder import METRICS_JSON
from ghost_pipe.jobs.queue import run_job
from ghost_pipe.jobs.spec import load_job
from ghost_pipe.report import FIGURE_NAMES, INDEX, REPORT_DIR

from pipeline_support import BUILDING, cli, job_dict, write_job

FRAMES = 9
CHUNK = 3
TOKENS_PER_FRAME = 5 + 9 * 7     # tiny preset at 126 x 98: 9 x 7 patches + camera + 4 registers
LAYERS = 4                       # the tiny preset's global layers
BUDGET = 3 * TOKENS_PER_FRAME * LAYERS   # three frames per layer: eviction from frame 3 on


@pytest.fixture(scope="module")
def ghost_run(tmp_path_factory):
    """A synthetic room with GT, GHOST eviction, all stages (so metrics too); its report made by the CLI."""
    tmp = tmp_path_factory.mktemp("report")
    scene = write_scene(tmp / "room", FRAMES, seed=5, width=168, height=126, gt_stride=8)
    job = write_job(tmp / "room.toml", job_dict("room", scene.sequence_dir, "7scenes",
                                                stream={"chunk_size": CHUNK, "policy": "ghost", "budget": BUDGET},
                                                evaluate={"max_frames": 3}))
    run_dir, _ = run_job(tmp / "outputs", load_job(job))
    result = cli("report", "room", "--root", str(tmp / "outputs"), "--no-progress")
    assert result.exit_code == 0, result.output
    assert f"report: {run_dir / REPORT_DIR / INDEX}" in result.output
    return run_dir


@pytest.fixture(scope="module")
def plain_run(tmp_path_factory):
    """Photographs (no GT), policy `recent`, stopped after the stream stage (no fused cloud, no metrics)."""
    tmp = tmp_path_factory.mktemp("report_plain")
    job = write_job(tmp / "plain.toml", job_dict("plain", BUILDING, stream={"chunk_size": 4, "policy": "recent",
                                                                            "budget": BUDGET, "camera_frames": 3}))
    run_dir, _ = run_job(tmp / "outputs", load_job(job), until="stream")
    result = cli("report", str(run_dir), "--no-progress")
    assert result.exit_code == 0, result.output
    return run_dir


def _assert_non_blank_png(path: Path) -> None:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", path.name
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    assert image is not None and image.shape[0] > 150 and image.shape[1] > 300, path.name
    assert float(image.std()) > 10.0, f"{path.name} looks blank"
    colours = np.unique(image.reshape(-1, 3), axis=0)
    assert len(colours) > 32, f"{path.name} has only {len(colours)} colours"


class _References(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.refs: list[str] = []
        self.tags: set[str] = set()

    def handle_starttag(self, tag, attrs):
        self.tags.add(tag)
        self.refs += [value for name, value in attrs if name in ("src", "href") and value]


def _references(report: Path) -> list[str]:
    parser = _References()
    parser.feed((report / INDEX).read_text(encoding="utf-8"))
    assert "script" not in parser.tags and "link" not in parser.tags
    return parser.refs


# The track stage's figures: drawn where it ran (and, for the cloud, where the input has a GT cloud); the plain
# run stops after the stream, on photographs.
TRACK_FIGURES = ("calibration", "cloud_top_down")


def _figures_of(which: str) -> list[str]:
    return [n for n in FIGURE_NAMES if which == "ghost_run" or n not in TRACK_FIGURES]


@pytest.mark.parametrize("which", ["ghost_run", "plain_run"])
def test_every_figure_is_written_and_not_blank(which, request):
    report = request.getfixturevalue(which) / REPORT_DIR
    for name in _figures_of(which):
        _assert_non_blank_png(report / f"{name}.png")
    assert sorted(p.name for p in report.iterdir()) == sorted([INDEX] + [f"{n}.png" for n in _figures_of(which)])
    assert not list(report.parent.glob(".report.tmp-*"))
    text = (report / INDEX).read_text(encoding="utf-8")
    assert "could not be drawn" not in text
    shown = text.count("Not shown")
    assert shown == (0 if which == "ghost_run" else len(TRACK_FIGURES)), text
    if which == "plain_run":
        assert "Not shown: the track stage has not run" in text


@pytest.mark.parametrize("which", ["ghost_run", "plain_run"])
def test_index_references_only_files_that_exist(which, request):
    report = request.getfixturevalue(which) / REPORT_DIR
    refs = _references(report)
    files = [r for r in refs if not r.startswith("#")]
    assert sorted(files) == sorted(f"{n}.png" for n in _figures_of(which))   # each figure once, nothing else
    for ref in files:
        assert "/" not in ref and ":" not in ref and (report / ref).is_file(), ref
    anchors = {r[1:] for r in refs if r.startswith("#")}
    text = (report / INDEX).read_text(encoding="utf-8")
    assert all(f'id="{a}"' in text for a in anchors)


class _Tables(HTMLParser):
    """A page's tables, each under the <h3> before it: {heading: {row header: its first cell's text}}."""

    def __init__(self) -> None:
        super().__init__()
        self.tables: dict[str, dict[str, str]] = {}
        self._open: str | None = None
        self._text = ""
        self._heading = self._row = ""

    def handle_starttag(self, tag, attrs):
        if tag in ("h3", "th", "td"):
            self._open, self._text = tag, ""

    def handle_data(self, data):
        if self._open:
            self._text += data

    def handle_endtag(self, tag):
        if tag != self._open:
            return
        text, self._open = self._text.strip(), None
        if tag == "h3":
            self._heading = text
            self.tables[text] = {}
        elif tag == "th":
            self._row = text
        else:               # a row's first cell is its value (the metrics' unit, direction and meaning follow)
            self.tables[self._heading].setdefault(self._row, text)


def _metrics_section(page: str) -> dict[str, dict[str, str]]:
    """The tables of the page's Metrics section alone (what lies between its heading and Parameters')."""
    assert page.count('<h2 id="metrics">') == 1 and page.count('<h2 id="parameters">') == 1
    section = page.split('<h2 id="metrics">')[1].split('<h2 id="parameters">')[0]
    parser = _Tables()
    parser.feed(section)
    return parser.tables


def test_metrics_section_shows_metrics_json(ghost_run):
    """Every reconstruction and depth figure of metrics.json is in its table of the Metrics section, with its
    value (read back as a number: the page rounds to 6 significant digits and groups thousands)."""
    metrics = json.loads((ghost_run / METRICS_JSON).read_text())
    tables = _metrics_section((ghost_run / REPORT_DIR / INDEX).read_text(encoding="utf-8"))
    assert "acc" in metrics["reconstruction"] and "abs_rel" in metrics["depth"]
    for group in ("reconstruction", "depth"):
        shown = tables[group]
        assert set(shown) == set(metrics[group]), group
        for key, value in metrics[group].items():
            if isinstance(value, (int, float)) and not isinstance(value, bool):
                assert float(shown[key].replace(",", "")) == pytest.approx(value, rel=1e-5, abs=1e-12), (group, key)
            else:
                assert shown[key] == str(value), (group, key)
    # Each figure with its unit and which direction is better (stages/metrics/catalog.py).
    section = (ghost_run / REPORT_DIR / INDEX).read_text(encoding="utf-8").split('<h2 id="metrics">')[1]
    assert "<th>acc</th>" in section
    row = section.split("<th>acc</th>")[1].split("</tr>")[0]
    assert "<td>m</td><td>lower</td><td>Accuracy: mean distance from each predicted point" in row
    row = section.split("<th>nc</th>")[1].split("</tr>")[0]
    assert "<td></td><td>higher</td><td>Normal consistency" in row


def test_page_content_follows_the_run(ghost_run, plain_run):
    ghost = (ghost_run / REPORT_DIR / INDEX).read_text(encoding="utf-8")
    assert "GT (black, dashed) Sim(3)-aligned" in ghost
    assert "Signals as the ghost policy stored" in ghost and f"{BUDGET:,}" in ghost
    assert "fixed random weights" in ghost
    plain = (plain_run / REPORT_DIR / INDEX).read_text(encoding="utf-8")
    assert "Not evaluated" in plain and "no GT trajectory" in plain
    assert "This run used policy &#x27;recent&#x27;" in plain
    # The camera-head cache's caption: the default bound (2,048) never reached; a bound of 3 passed, with the
    # benchmark's measured cost of the nearest measured bound.
    assert "never reached the bound" in ghost and "newest 2048 frames" in ghost
    assert "newest 3 frames" in plain and "the nearest measured bound, 256 frames, moved the rotations" in plain


def test_retention_record_and_signals_equal_a_direct_run(ghost_run):
    """Stream the same frames with the same model and policy outside the pipeline; at every chunk end the
    recorded shares are the layers' frame_index counts, and every frame's stored signals are the state's."""
    from ghost_pipe.stages.decoded_frames import load_frame
    from ghost_pipe.stages.predictor import ModelParams, load_model
    from ghost_pipe.stages.stream import StreamParams, stream_state
    from ghost_pipe.stages.stream_outputs import read_stream_table

    retention = ds.dataset(ghost_run / "stream" / "retention").to_table().to_pylist()
    signals = ds.dataset(ghost_run / "stream" / "signals").to_table().sort_by("frame_index").to_pylist()
    stream = read_stream_table(ghost_run).to_pylist()
    assert sorted({r["frames_seen"] for r in retention}) == [3, 6, 9] and len(signals) == FRAMES
    threads = torch.get_num_threads()
    torch.set_num_threads(1)      # as the job (threads = 1): the same eviction decisions bit for bit
    try:
        model = load_model(ModelParams(preset="tiny", device="cpu", seed=1))
        state = stream_state(model, StreamParams(chunk_size=CHUNK, policy="ghost", budget=BUDGET), (98, 126))
        for t, row in enumerate(stream):
            out = model.step(load_frame(ghost_run / "frames" / "images" / f"{t:06d}.png"), state)
            expected = state.signals[out.frame_index]
            stored = signals[t]
            assert stored["frame_index"] == t
            assert stored["s_cam"] == expected.s_cam and stored["s_geo"] == expected.s_geo
            for name in ("s_sal", "conf_depth", "conf_points"):
                np.testing.assert_array_equal(np.asarray(stored[name], np.float32), getattr(expected, name).numpy())
            assert row["kv_layer_tokens"] == [layer.length for layer in state.cache.layers]
            assert row["camera_kv_bytes"] == state.camera_cache.nbytes
            assert row["kv_bytes"] == state.kv_bytes()
            if state.frames_seen % CHUNK:
                continue
            n = state.frames_seen
            moment = [r for r in retention if r["frames_seen"] == n]
            for layer in state.cache.layers:
                rows = sorted((r for r in moment if r["layer"] == layer.layer), key=lambda r: r["bin"])
                # The bins partition the frames seen so far.
                assert rows[0]["frame_start"] == 0 and rows[-1]["frame_end"] == n
                assert all(a["frame_end"] == b["frame_start"] for a, b in zip(rows, rows[1:]))
                frames = layer.frame_index.reshape(-1)
                for r in rows:
                    held = int(((frames >= r["frame_start"]) & (frames < r["frame_end"])).sum())
                    assert r["retained"] == held
                    assert r["share"] == pytest.approx(held / frames.numel(), rel=1e-12)
                    assert r["layer_positions"] == layer.length and r["budget"] == layer.budget
                assert sum(r["retained"] for r in rows) == frames.numel()
                assert sum(r["share"] for r in rows) == pytest.approx(1.0)
        # The budget was binding: the last moment holds three frames' worth of nine, from more than three frames.
        last = state.cache.layers[0]
        assert last.length == BUDGET // LAYERS < FRAMES * TOKENS_PER_FRAME
        assert len(torch.unique(last.frame_index)) > 3
    finally:
        torch.set_num_threads(threads)
