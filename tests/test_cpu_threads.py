"""`[model] threads = 0` on a CPU: the faster of one thread and torch's default, measured once per machine and
shape and remembered (stages/cpu_threads.py); a stream that chose equals one told the chosen count, bit for bit."""

from __future__ import annotations

import json

import pytest
import torch

from ghost_pipe.stages import cpu_threads
from tests.pipeline_support import BUILDING, assert_same_outputs, cli_subprocess, job_dict, write_job


def _work(n: int) -> None:
    a = torch.ones(n, n)
    for _ in range(3):
        a = a @ a / n


def test_the_faster_count_is_chosen_measured_once_and_remembered(tmp_path, monkeypatch):
    monkeypatch.setenv("GHOST_PIPE_CACHE", str(tmp_path / "cache"))
    previous = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        calls = []

        def step():
            calls.append(torch.get_num_threads())
            _work(64)

        shape = {"preset": "tiny", "height": 98, "width": 126, "compute_dtype": "fp32"}
        first = cpu_threads.choose_threads(shape, step)
        assert first["how"] == "measured" and set(first["seconds"]) == {"1", "2"}
        # The faster of the two medians, each over REPEATS steps after a warm-up (and a first probe at 2).
        assert first["threads"] == int(min(first["seconds"], key=first["seconds"].get))
        assert calls.count(1) == cpu_threads.REPEATS + 1 and calls.count(2) == cpu_threads.REPEATS + 3
        assert torch.get_num_threads() == 2                     # the probe leaves the count as it found it
        calls.clear()
        again = cpu_threads.choose_threads(shape, step)
        assert again == {"threads": first["threads"], "how": "cached", "seconds": first["seconds"]} and not calls
        # Another shape is measured on its own; a cache file that is not JSON is measured past, not fatal.
        assert cpu_threads.choose_threads({**shape, "width": 70}, step)["how"] == "measured"
        (tmp_path / "cache" / cpu_threads.FILE).write_text("{not json")
        assert cpu_threads.choose_threads(shape, step)["how"] == "measured"
        (saved,) = json.loads((tmp_path / "cache" / cpu_threads.FILE).read_text()).values()
        assert saved["chosen"] == "measured" and saved["threads"] in (1, 2)
    finally:
        torch.set_num_threads(previous)


def test_a_compute_bound_step_keeps_the_default_after_one_probe(tmp_path, monkeypatch):
    monkeypatch.setenv("GHOST_PIPE_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(cpu_threads, "PROBE_LIMIT_S", 0.0)       # any step is "slow": compute-bound
    previous = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        calls = []
        choice = cpu_threads.choose_threads({"preset": "vggt-1b"}, lambda: calls.append(_work(32)))
        assert choice["threads"] == 2 and choice["how"] == "compute-bound" and len(calls) == 2   # warm-up + one
    finally:
        torch.set_num_threads(previous)


@pytest.mark.slow     # 15-50 s on two cores; CI runs it in its slow pass
def test_a_stream_that_chose_its_threads_equals_one_told_the_count(tmp_path):
    """Two cores for torch (OMP_NUM_THREADS=2), `threads = 0`: the stream measures, says what it chose in a
    `cpu_threads` event, and its outputs are those of the same job with that count given."""
    env = {"OMP_NUM_THREADS": "2", "GHOST_PIPE_CACHE": str(tmp_path / "cache")}
    auto = write_job(tmp_path / "auto.toml", job_dict("auto", BUILDING, model={"threads": 0}))
    done = cli_subprocess("run", str(auto), "--root", str(tmp_path / "a"), env=env, timeout=300)
    assert done.returncode == 0, done.stderr
    events = [json.loads(line) for line in (tmp_path / "a" / "auto" / "events.jsonl").read_text().splitlines()]
    (chosen,) = [e for e in events if e["event"] == "cpu_threads"]
    assert chosen["how"] == "measured" and chosen["threads"] in (1, 2)
    told = write_job(tmp_path / "told.toml", job_dict("auto", BUILDING, model={"threads": chosen["threads"]}))
    done = cli_subprocess("run", str(told), "--root", str(tmp_path / "b"), env=env, timeout=300)
    assert done.returncode == 0, done.stderr
    assert_same_outputs(tmp_path / "a" / "auto", tmp_path / "b" / "auto")
    # A second job of the same shape here takes the remembered count without measuring.
    again = cli_subprocess("run", str(auto), "--root", str(tmp_path / "c"), env=env, timeout=300)
    assert again.returncode == 0, again.stderr
    events = [json.loads(line) for line in (tmp_path / "c" / "auto" / "events.jsonl").read_text().splitlines()]
    assert [(e["threads"], e["how"]) for e in events if e["event"] == "cpu_threads"] == [(chosen["threads"], "cached")]
