"""`ghost-pipe plan` (and `run --dry-run`, `submit --dry-run`): what a job will do, before an overnight run.

For a job file and its run folder: which stages run and which are kept, and for each re-run the parameters
that changed (old -> new) or the stage before it that re-runs; the frames to decode; the per-layer KV
budgets; the predicted peak KV memory against the device's memory and against the full cache; the disk the
run will write against the free space; and an ETA. It answers in a second or two whatever the model: the
checkpoint's keys and shapes come from its header (model/checkpoint.read_shapes), no weights are loaded, and
the ETA is the step time recorded by the last stream of the same shape on this machine (io/step_times.py), or
else an estimate from the model's FLOP count at this machine's measured matmul rate (labelled so);
`--calibrate N` measures N steps instead (that loads the model: minutes for vggt-1b).
Nothing is written to the run folder (not even the checkpoint's hash record); reading a Long3D scene may
extract its archive once, as any reader of it would.
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path
from typing import Any

from ghost_pipe.io import step_times
from ghost_pipe.io.run_folder import JOB_FILE
from ghost_pipe.jobs.backends.registry import make_executor
from ghost_pipe.jobs.disk_space import kv_bytes_at_end, predicted_bytes
from ghost_pipe.jobs.limits import physical_memory_bytes
from ghost_pipe.jobs.runner import Runner
from ghost_pipe.jobs.spec import JobSpec
from ghost_pipe.stages.registry import REGISTRY

MIB = 2**20


def layer_budgets(spec: JobSpec, height: int, width: int) -> list[int] | None:
    """The eviction policy's per-layer budgets for frames of height x width (None: the full cache)."""
    s = spec.data["stream"]
    if s["policy"] == "full":
        return None
    from ghost_pipe.eviction import make_policy
    from ghost_pipe.model import get_config
    cfg = get_config(spec.data["model"]["preset"])
    policy = make_policy(s["policy"], s["budget"], cfg.depth, s["allocation"] or None, **dict(s["policy_params"]))
    policy.set_tokens_per_frame(cfg.tokens_per_frame(height, width))
    return list(policy.budgets)


def device_memory(runner: Runner) -> tuple[str, int | None]:
    """(what, bytes) of the memory the KV cache lives in: the GPU's where the executor knows it, else RAM."""
    if runner.stream_device().startswith("cuda"):
        known = runner.executor.device_memory(runner.spec)
        return known if known else ("GPU memory (not known here)", None)
    return "RAM", physical_memory_bytes()


def calibrate(spec: JobSpec, steps: int) -> dict[str, Any] | None:
    """Seconds per frame of the job's model on its device, from `steps` steps on the input's first frames
    (the first step, with its one-off costs, not counted)."""
    if steps < 2 or spec.data["model"]["predictor"] == "oracle":
        return None
    from ghost_pipe.stages.inputs import iter_selected, open_source, preprocess
    from ghost_pipe.stages.predictor import load_model
    from ghost_pipe.stages.stream import stream_state
    model = load_model(spec.params("model"))
    source, _ = open_source(spec.input_path, spec.input_kind)
    frames = []
    for frame in iter_selected(source, spec.params("decode")):
        frames.append(preprocess(frame, spec.params("decode")))
        if len(frames) == steps:
            break
    state = stream_state(model, spec.params("stream"), tuple(frames[0].shape[1:]))
    times = []
    for image in frames:
        t0 = time.perf_counter()
        model.step(image.to(model.device), state)
        if str(model.device).startswith("cuda"):
            import torch
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    if len(times) < 2:
        return None
    per_frame = sum(times[1:]) / len(times[1:])
    return {"steps": len(times), "seconds_per_frame": per_frame, "device": str(model.device)}


def job_shape(spec: JobSpec, device: str, height: int, width: int) -> dict[str, Any]:
    """The keys a recorded step time must match (io/step_times.py): the machine and the work's shape."""
    import torch
    model, stream = spec.data["model"], spec.data["stream"]
    return {"cpu": step_times.cpu_model(), "device": device.split(":")[0], "preset": model["preset"],
            "height": height, "width": width, "policy": stream["policy"], "budget": stream["budget"],
            "threads": model["threads"] or torch.get_num_threads()}


def matmul_gflops(seconds: float = 0.2) -> float:
    """This machine's float32 matmul rate (GFLOP/s) on 512 x 512 products with torch's threads."""
    import torch
    a, b = torch.randn(512, 512), torch.randn(512, 512)
    a @ b                                   # one-off costs (thread pool, first allocation)
    n, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        a @ b
        n += 1
    return 2 * 512**3 * n / (time.perf_counter() - start) / 1e9


def flop_estimate(spec: JobSpec, height: int, width: int, frames: int) -> dict[str, Any]:
    """Seconds per frame from the FLOP count: every weight multiplies every token once (2 FLOPs), plus the
    global attention over the cache (QK^T and AV: 4 x dim FLOPs per query-key pair, the cache at its budget
    or, for the full cache, its mean length over the video: half the frames), at this machine's matmul rate.
    A floor: real steps also pay small ops, memory traffic and the heads' convolutions at full resolution."""
    import torch

    from ghost_pipe.model import StreamVGGT, get_config
    cfg = get_config(spec.data["model"]["preset"])
    with torch.device("meta"):
        params = sum(p.numel() for p in StreamVGGT(cfg).parameters())
    tokens = cfg.tokens_per_frame(height, width)
    s = spec.data["stream"]
    keys = s["budget"] / cfg.depth if s["policy"] != "full" else tokens * max(frames, 1) / 2
    flops = 2 * params * tokens + 4 * cfg.embed_dim * tokens * keys * cfg.depth
    rate = matmul_gflops()
    return {"source": "estimate", "seconds_per_frame": flops / (rate * 1e9), "gflop_per_frame": flops / 1e9,
            "gflops": rate}


def eta(spec: JobSpec, device: str, height: int, width: int, frames: int,
        calibrate_steps: int) -> dict[str, Any] | None:
    """The stream's seconds per frame: measured now (--calibrate), recorded on this machine, or estimated."""
    if spec.data["model"]["predictor"] == "oracle":
        return None
    if calibrate_steps >= 2:
        measured = calibrate(spec, calibrate_steps)
        return {**measured, "source": "measured"} if measured else None
    recorded = step_times.lookup(job_shape(spec, device, height, width))
    if recorded:
        return {"source": "recorded", "seconds_per_frame": recorded["seconds_per_frame"],
                "frames": recorded["frames"], "at": recorded["at"], "device": recorded["device"]}
    if device.startswith("cuda"):
        return None                # the GPU's rate is not measured without initialising CUDA here
    return flop_estimate(spec, height, width, frames)


def kv_element_size(spec: JobSpec, device: str) -> int:
    """Bytes of one cached K or V element: bf16 (2) on CUDA, where the step always autocasts and the cache
    keeps the autocast dtype (model/layers/attention.py), and on a CPU running bf16; float32 (4) otherwise."""
    if str(device).startswith("cuda"):
        return 2
    dtype = spec.data["model"].get("dtype", "fp32")
    if dtype == "auto":
        from ghost_pipe.model.checkpoint import cpu_has_bf16
        return 2 if cpu_has_bf16() else 4
    return 2 if dtype == "bf16" else 4


def _say_what_does_nothing(stages: list[dict], spec: JobSpec, frames: int, kind: str) -> list[dict]:
    """A stage planned to run that will only record that it had nothing to do (refine on a run shorter than
    its min_frames, evaluate on an input without ground truth) says so beside its reason."""
    from ghost_pipe.stages.evaluate import wants_evaluation
    idle = {"refine": spec.params("refine").wants(frames) if isinstance(frames, int) else None,
            "evaluate": None if wants_evaluation(spec.params("evaluate"), kind) else
            f"the input ({kind}) has no ground truth"}
    return [{**s, "reason": f"{s['reason']}; it will do nothing: {idle[s['stage']]}"}
            if s["action"] == "run" and idle.get(s["stage"]) else s for s in stages]


def make_plan(run_dir: Path, spec: JobSpec, *, force=(), until: str | None = None,
              calibrate_steps: int = 0, executor=None) -> dict[str, Any]:
    # No executor: the job as the local backend would run it here.
    runner = Runner(run_dir, spec, force=force, until=until,
                    executor=executor if executor is not None else make_executor())
    info = runner.validate()
    height, width, frames = info["height"], info["width"], info["frames_estimate"]
    exists = (run_dir / JOB_FILE).is_file()
    stages = _say_what_does_nothing(runner.plan(record=False), spec, frames, info["kind"])
    device = runner.stream_device()
    what, memory = device_memory(runner)
    element = kv_element_size(spec, device)
    kv_peak = kv_bytes_at_end(spec, height, width, frames, element)
    full = JobSpec({**spec.data, "stream": {**spec.data["stream"], "policy": "full"}}, spec.origin)
    kv_full = kv_bytes_at_end(full, height, width, frames, element)
    running = {s["stage"] for s in stages if s["action"] == "run"}
    disk = {stage.name: predicted_bytes(stage.name, spec, height, width, frames) for stage in REGISTRY
            if "disk" in stage.preflight and stage.name in running}
    existing = run_dir.resolve()
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent                     # the file system the run folder will be made on
    try:
        free = shutil.disk_usage(existing).free
    except OSError:
        free = None
    timing = eta(spec, device, height, width, frames, calibrate_steps) if "stream" in running else None
    return {"job": spec.name, "run_dir": str(run_dir), "exists": exists, "input": str(spec.input_path),
            "kind": info["kind"], "frames": frames, "height": height, "width": width, "stages": stages,
            "predictor": spec.data["model"]["predictor"],
            "policy": spec.data["stream"]["policy"], "budget": spec.data["stream"]["budget"],
            "layer_budgets": layer_budgets(spec, height, width), "device": device, "memory_what": what,
            "memory_bytes": memory, "kv_peak_bytes": kv_peak, "kv_full_bytes": kv_full,
            "disk_bytes": disk, "disk_free_bytes": free,
            "calibration": timing, "eta_s": timing["seconds_per_frame"] * frames if timing else None,
            "known_intrinsics": ({**spec.known_intrinsics.record(), "origin": spec.known_intrinsics.origin}
                                 if spec.known_intrinsics is not None else None),
            "spec_toml": spec.to_toml()}


def _mib(n: int | None) -> str:
    return "?" if n is None else f"{n / MIB:,.1f} MiB" if n < 10 * 2**30 else f"{n / 2**30:,.2f} GiB"


def format_plan(plan: dict[str, Any], show_spec: bool = True) -> str:
    lines = [f"job {plan['job']}: {plan['run_dir']} ({'existing run folder' if plan['exists'] else 'new'})",
             f"input {plan['input']} ({plan['kind']}): {plan['frames']} frames to decode at "
             f"{plan['width']}x{plan['height']}"]
    k = plan.get("known_intrinsics")
    if k and "per_frame" in k:
        lines.append(f"known intrinsics per frame ({k['origin']}): {k['per_frame']['rows']} rows, each frame's "
                     "camera at the source resolution used in place of the predicted one")
    elif k:
        lines.append(f"known intrinsics ({k['origin']}): fx {k['fx']:g}, fy {k['fy']:g}, cx {k['cx']:g}, cy "
                     f"{k['cy']:g} px at the source resolution, used in place of the predicted ones")
    lines.append("stages:")
    for s in plan["stages"]:
        lines.append(f"  {s['stage']:<9} {s['action']:<11} {s['reason']}")
    if plan.get("predictor") == "oracle":
        lines.append("KV cache: none: the oracle predictor streams the input's ground truth, no model runs")
    elif plan["layer_budgets"] is None:
        lines.append("KV cache: policy full (no eviction): grows with every frame")
    else:
        b = plan["layer_budgets"]
        lines.append(f"KV cache: policy {plan['policy']}, budget {plan['budget']:,} positions over {len(b)} "
                     f"layers: per layer {', '.join(str(x) for x in b)}")
    share = (f", {plan['kv_peak_bytes'] / plan['memory_bytes']:.1%} of its {_mib(plan['memory_bytes'])} "
             f"{plan['memory_what']}") if plan["memory_bytes"] else ""
    if plan.get("predictor") == "oracle":
        lines.append(f"KV memory: 0 MiB (no KV cache) on {plan['device']}")
    else:
        lines.append(f"KV memory: peak about {_mib(plan['kv_peak_bytes'])} on {plan['device']}{share}; the full "
                     f"cache would reach {_mib(plan['kv_full_bytes'])} after {plan['frames']} frames")
    if plan["disk_bytes"]:
        parts = ", ".join(f"{stage} about {_mib(n)}" for stage, n in plan["disk_bytes"].items())
        lines.append(f"disk: {parts}; {_mib(plan['disk_free_bytes'])} free")
    c = plan["calibration"]
    if c:
        how = {"measured": lambda: f"measured over {c['steps'] - 1} steps on {c['device']}",
               "recorded": lambda: (f"recorded by a {c['frames']}-frame stream of this shape on this machine "
                                    f"({c['device']}, {c['at'][:10]})"),
               "estimate": lambda: (f"an ESTIMATE: {c['gflop_per_frame']:,.1f} GFLOP a frame at this machine's "
                                    f"{c['gflops']:,.0f} GFLOP/s matmul rate, a floor; `--calibrate 3` measures")}
        lines.append(f"ETA: stream about {_duration(plan['eta_s'])} ({c['seconds_per_frame']:.3f} s a frame, "
                     f"{how[c['source']]()}; a full cache slows as it grows)")
    elif plan["device"].startswith("cuda") and any(s["stage"] == "stream" and s["action"] == "run"
                                                  for s in plan["stages"]):
        lines.append("ETA: not known for this GPU yet (no stream of this shape recorded here); "
                     "`--calibrate 3` measures")
    if show_spec:
        lines += ["", "resolved job.toml:", plan["spec_toml"].rstrip()]
    return "\n".join(lines)


def _duration(seconds: float | None) -> str:
    if seconds is None:
        return "?"
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 7200:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"
