"""The policy, stage and export-format registries are the only lists: the job spec, the README, the CLI and
make_policy follow them."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from ghost_pipe.eviction import EvictionPolicy, FullPolicy, make_policy
from ghost_pipe.eviction.budgets import BudgetError
from ghost_pipe.eviction.registry import PolicyError
from ghost_pipe.eviction.registry import REGISTRY
from ghost_pipe.jobs.spec import JobSpecError, defaults, merge_tables, parse
from ghost_pipe.stages.export_formats import EXPORT_FORMATS, FORMAT_NAMES, formats_help
from ghost_pipe.stages.registry import SECTIONS, STAGE_NAMES, STAGES

DOCS = Path(__file__).resolve().parents[1] / "docs"


def readme_policy_table() -> dict[str, str]:
    """`| `name` | rule |` rows of docs/eviction.md's policy table."""
    text = (DOCS / "eviction.md").read_text()
    start = text.index("| policy | rule |")
    rows = {}
    for line in text[start:].splitlines()[2:]:
        m = re.match(r"^\| `([a-z-]+)` \| (.*) \|$", line)
        if not m:
            break
        rows[m.group(1)] = m.group(2)
    return rows


def test_docs_policy_table_is_the_registry():
    assert readme_policy_table() == {name: entry.summary for name, entry in REGISTRY.items()}


@pytest.mark.parametrize("name", list(REGISTRY))
def test_every_registered_policy_builds(name):
    policy = make_policy(name, None if name == "full" else 4096, 4)
    assert isinstance(policy, EvictionPolicy)
    assert isinstance(policy, FullPolicy) == (name == "full")


def test_policy_errors_name_the_registry():
    with pytest.raises(PolicyError, match="known: " + ", ".join(REGISTRY)):
        make_policy("lru", 4096, 4)
    with pytest.raises(BudgetError, match="needs a positive total KV budget"):
        make_policy("ghost", None, 4)
    with pytest.raises(PolicyError, match="takes no parameters"):
        make_policy("recent", 4096, 4, w_cam=1.0)


def test_spec_sections_are_the_stage_registry_sections():
    assert set(defaults()) == {"job", "input", "limits", "slurm"} | set(SECTIONS)
    assert {s for stage in STAGES.values() for s in stage.sections} <= set(defaults())
    assert STAGE_NAMES == ("decode", "stream", "track", "refine", "fuse", "mesh", "evaluate")


def test_the_stage_graph_is_declared_in_the_registry_and_runs_in_its_order():
    """Every stage reads only stages before it (the registry's order is a topological one), a stage with
    more than its own section has an identity covering the others, and `dependents` is the transitive
    closure of `reads`, computed here a second way (a fixed point over the edges)."""
    from ghost_pipe.stages.registry import dependents
    for method in ("tsdf", "poisson"):
        data = merge_tables(defaults(), {"mesh": {"method": method}})
        edges = {name: set(STAGES[name].reads_for(data)) for name in STAGE_NAMES}
        for i, name in enumerate(STAGE_NAMES):
            assert edges[name] <= set(STAGE_NAMES[:i]), name
            assert len(STAGES[name].sections) == 1 or STAGES[name].identity in ("input", "model"), name
        for name in STAGE_NAMES:
            closure, grew = {name}, True
            while grew:
                more = {later for later, reads in edges.items() if reads & closure} - closure
                closure, grew = closure | more, bool(more)
            assert set(dependents(data, name)) == closure
            assert list(dependents(data, name)) == [s for s in STAGE_NAMES if s in closure]
        # What a change to [fuse] re-runs: fuse, and the mesh only when it meshes fused.ply.
        assert dependents(data, "fuse") == (("fuse", "mesh") if method == "poisson" else ("fuse",))
        assert dependents(data, "refine") == ("refine", "fuse", "mesh", "evaluate")


def test_spec_validation_is_each_sections_own(tmp_path):
    base = {"input": {"path": str(tmp_path)}, "job": {"name": "j"}}
    with pytest.raises(JobSpecError, match=r"\[stream\] policy 'lru' is unknown; known: " + ", ".join(REGISTRY)):
        parse({**base, "stream": {"policy": "lru", "budget": 10}}, "job.toml", tmp_path)
    with pytest.raises(JobSpecError, match=r"job.toml: \[model\] threads must be >= 0"):
        parse({**base, "model": {"threads": -1}}, "job.toml", tmp_path)
    with pytest.raises(JobSpecError, match=r"\[model\] .*preset"):
        parse({**base, "model": {"preset": "nope"}}, "job.toml", tmp_path)
    with pytest.raises(JobSpecError, match="oracle"):
        parse({**base, "model": {"predictor": "oracle"}, "stream": {"policy": "ghost", "budget": 10}}, "job.toml",
              tmp_path)


def test_recent_takes_the_cosine_temperature_as_ghost_does():
    recent = make_policy("recent", 40_000, 24, "cosine", tau=0.3)
    ghost = make_policy("ghost", 40_000, 24, "cosine", tau=0.3)
    assert recent.budgets == ghost.budgets != make_policy("recent", 40_000, 24, "cosine").budgets


def test_docs_export_formats_are_the_registry():
    m = re.search(r"ghost-pipe export JOB --format ([a-z|]+)", (DOCS / "jobs.md").read_text())
    assert m and tuple(m.group(1).split("|")) == FORMAT_NAMES


def test_cli_export_choices_and_help_are_the_registry():
    from ghost_pipe.cli import main
    option = next(p for p in main.commands["export"].params if p.name == "fmt")
    assert tuple(option.type.choices) == FORMAT_NAMES and option.help == formats_help()
    assert all(f"{name}: {fmt.description}" in option.help for name, fmt in EXPORT_FORMATS.items())


def test_export_inputs_name_the_stage_that_writes_them():
    for fmt in EXPORT_FORMATS.values():
        for needed in fmt.needs:
            assert needed.path in STAGES[needed.stage].outputs, (fmt.name, needed)
