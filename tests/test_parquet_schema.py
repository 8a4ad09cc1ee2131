"""Every Parquet column describes itself (issue 32): the description declared beside its type is in the file
as Arrow field metadata, `ghost-pipe schema` lists exactly what a real run writes, and the README's table
reference is that command's Markdown."""

from __future__ import annotations

import re
from pathlib import Path

import pandas as pd
import pyarrow.dataset as ds
import pyarrow.parquet as pq
import pytest

from ghost_pipe.io.parquet_schemas import RUN, TABLES, describe_tables, field_description, get_table, type_name
from tests.pipeline_support import cli, job_dict, write_job

README = Path(__file__).resolve().parents[1] / "README.md"
SIZE = (84, 64)
# Refine on a short oracle path: loops forced by a low similarity and a short exclusion, so that its two
# tables are written too (as tests/test_refine.py's SHORT, on fewer frames).
REFINE = {"min_frames": 12, "keyframe_interval": 4, "exclusion_frames": 8, "similarity": -1.0, "max_loops": 2,
          "suppression_frames": 0, "window": 3}


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    """A 16-frame oracle run of a synthetic room through every stage that writes a table (refine included),
    in 2 chunks; and `ghost-pipe results --format parquet` over its root."""
    from ghost_pipe.datasets.synthetic import write_scene
    root = tmp_path_factory.mktemp("schema")
    write_scene(root / "scene", 16, seed=3, width=SIZE[0], height=SIZE[1], gt_stride=4)
    job = write_job(root / "tables.toml", job_dict(
        "tables", root / "scene" / "seq-01", kind="7scenes", decode={"width": SIZE[0]},
        model={"predictor": "oracle"}, stream={"chunk_size": 8}, refine=REFINE,
        fuse={"voxel_size": 0.05, "conf_percentile": 0.0}, mesh={"method": "none"}, evaluate={"max_frames": 4}))
    result = cli("run", str(job), "--root", str(root / "out"))
    assert result.exit_code == 0, result.output
    done = cli("results", "--root", str(root / "out"), "--format", "parquet", "--out", str(root / "results.parquet"))
    assert done.exit_code == 0, done.output
    return root / "out" / "tables"


def _pattern(rel: Path) -> str:
    """A file's path in the run folder as the reference writes it (a part's chunk index as NNNNN)."""
    return re.sub(r"part-\d{5}\.parquet$", "part-NNNNN.parquet", rel.as_posix())


def _files(run_dir: Path) -> dict[str, list[Path]]:
    found: dict[str, list[Path]] = {}
    for path in sorted(run_dir.rglob("*.parquet")):
        found.setdefault(_pattern(path.relative_to(run_dir)), []).append(path)
    return found


def test_every_column_of_every_table_a_run_writes_reads_back_with_its_description(run):
    files = _files(run)
    assert len(files) == 7, sorted(files)         # frames, stream parts, retention, signals, track, refine x 2
    declared = {t.path: t for t in TABLES if t.folder == RUN}
    for pattern, paths in files.items():
        schema = declared[pattern].schema
        for path in paths:
            for read in (pq.read_schema(path), pq.ParquetFile(path).schema_arrow, pq.read_table(path).schema):
                assert read.names == schema.names, path
                for field in read:
                    assert field_description(field), (path, field.name)
                    assert field_description(field) == field_description(schema.field(field.name)), field.name
            # pandas reads the same columns and values: only metadata was added.
            frame = pd.read_parquet(path)
            assert list(frame.columns) == schema.names and len(frame) == pq.read_metadata(path).num_rows
        # A folder of parts read as one dataset (as the README says to) keeps the descriptions.
        if pattern.endswith("part-NNNNN.parquet"):
            folder = ds.dataset(paths[0].parent, format="parquet")
            assert all(field_description(f) for f in folder.schema)
            assert folder.count_rows() == sum(pq.read_metadata(p).num_rows for p in paths)
    results = pq.read_schema(run.parents[1] / "results.parquet")
    assert results.names == get_table("results").schema.names
    assert all(field_description(f) == field_description(get_table("results").schema.field(f.name))
               for f in results)


def _markdown_tables(text: str) -> dict[str, tuple[str, list[tuple[str, str, str]]]]:
    """`ghost-pipe schema --format markdown` read back: name -> (location, [(column, type, description)])."""
    tables: dict[str, tuple[str, list[tuple[str, str, str]]]] = {}
    current = None
    for line in text.splitlines():
        head = re.match(r"^#### `([a-z-]+)`: `(.+)`$", line)
        if head:
            current = head.group(1)
            tables[current] = (head.group(2), [])
        elif current and line.startswith("| `"):
            cells = [c.strip().replace("\\|", "|") for c in re.split(r"(?<!\\)\|", line.strip())[1:-1]]
            tables[current][1].append((cells[0].strip("`"), cells[1], cells[2]))
    return tables


def test_schema_command_lists_exactly_the_tables_and_columns_a_run_writes(run):
    result = cli("schema", "--format", "markdown")
    assert result.exit_code == 0, result.output
    listed = _markdown_tables(result.output)
    in_run = {loc.removeprefix(f"{RUN}/"): cols for loc, cols in listed.values() if loc.startswith(f"{RUN}/")}
    from_files = {}
    for pattern, paths in _files(run).items():
        schema = pq.read_schema(paths[0])
        type_of = {f.name: type_name(f.type) + (", nullable" if f.nullable else "") for f in schema}
        from_files[pattern] = [(f.name, type_of[f.name], field_description(f)) for f in schema]
    assert in_run == from_files
    results = pq.read_schema(run.parents[1] / "results.parquet")
    assert listed["results"][1] == [(f.name, type_name(f.type) + ", nullable", field_description(f))
                                    for f in results]
    assert set(listed) == {t.name for t in TABLES}
    # The text form names the same tables and columns; TABLE narrows it to one.
    text = cli("schema")
    assert text.exit_code == 0
    for name, (location, cols) in listed.items():
        assert f"{name}  {location}" in text.output
        assert all(re.search(rf"^  {re.escape(c)}  ", text.output, re.M) for c, _, _ in cols)
    one = cli("schema", "signals", "--format", "markdown")
    assert one.exit_code == 0 and list(_markdown_tables(one.output)) == ["signals"]


def test_schema_command_refuses_an_unknown_table_in_one_line():
    result = cli("schema", "nope")
    assert result.exit_code == 2 and "Traceback" not in result.output
    assert "unknown table 'nope'; known: frames, stream" in result.output.strip().splitlines()[-1]


def test_every_declared_column_has_a_one_line_description():
    for table in TABLES:
        for field in table.schema:
            text = field_description(field)
            assert text and "\n" not in text and len(text) < 200, (table.name, field.name)


def test_docs_table_reference_is_the_generated_one():
    text = (README.parent / "docs" / "outputs.md").read_text()
    begin = re.search(r"<!-- BEGIN generated by `ghost-pipe schema --format markdown`[^>]*-->\n", text)
    end = text.index("<!-- END generated -->")
    assert begin and text[begin.end():end] == describe_tables(TABLES, "markdown"), \
        "docs/outputs.md is stale: paste `ghost-pipe schema --format markdown` between its markers"
    # A user's clone has no ../shared: the README and its pages point only at what the repository holds.
    for page in [README, *sorted((README.parent / "docs").glob("*.md"))]:
        assert "../shared" not in page.read_text(), page
