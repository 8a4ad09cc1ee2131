"""A step's outputs on the host, for the background writer, without stopping the device.

On a CPU the outputs already are host tensors: a HostFrame holds them as they are (the model makes new ones
every step, so nothing overwrites them). On CUDA each frame gets a slot of page-locked (pinned) buffers, one
per output, filled by `copy_(non_blocking=True)` on the step's stream, with an event recorded after the
copies: the stepping thread goes straight on to the next step, and the writer thread waits on that event
alone before it reads the slot. The copies queue behind the step's kernels on the same stream, so they read
finished outputs, and the caching allocator may reuse the outputs' device memory only for kernels queued after
them. No `.cpu()`, `.item()` or `float()` on the device outputs is left in the stream loop: those would each
wait for the step to finish.

The input frame goes the other way the same way (`upload`: pinned, non-blocking).

Slots are few (`slots`) and come back when the writer is done with them: `take` blocks while all are out,
which bounds the frames in flight (host memory) as the writer's queue bounds its tasks.
"""

from __future__ import annotations

import queue
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import torch

# What the writer reads of a StepOutput: the maps it stores, what the Parquet row and the signals derive from.
OUTPUTS = ("depth", "depth_conf", "points", "points_conf", "pose_enc", "extrinsic", "intrinsic", "patch_tokens")
SIGNALS = ("s_sal", "conf_depth", "conf_points")


@dataclass
class HostFrame:
    """One frame's outputs (and, when the policy computed them, its signals) as host tensors."""

    slot: int
    frame_index: int
    patch_size: int
    tensors: dict[str, torch.Tensor]
    signals: dict[str, torch.Tensor | float] | None    # s_cam, s_geo and SIGNALS; None: to be computed
    ready: Callable[[], None] = field(default=lambda: None)   # blocks until the copies have landed

    def __getattr__(self, name: str):
        # StepOutput's attribute names, so that functions of a StepOutput (the row, the signals) take a HostFrame.
        tensors = self.__dict__.get("tensors", {})
        if name in tensors:
            return tensors[name]
        raise AttributeError(name)


class StepTimer:
    """A step's wall time without a host sync: CUDA events on a CUDA device, perf_counter elsewhere."""

    def __init__(self, device: torch.device | str) -> None:
        self.cuda = torch.device(device).type == "cuda"
        if self.cuda:
            self._start, self._end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            self._start.record()
        else:
            self._t0 = time.perf_counter()

    def stop(self) -> "StepTimer":
        if self.cuda:
            self._end.record()
        else:
            self._ms = (time.perf_counter() - self._t0) * 1000.0
        return self

    def milliseconds(self) -> float:
        """The step's time; on CUDA this waits for the step's end event (call it on the writer thread)."""
        if self.cuda:
            self._end.synchronize()
            return float(self._start.elapsed_time(self._end))
        return self._ms


class HostFrames:
    """Slots of host copies of step outputs: `take(out, signals)` -> HostFrame; `give_back(frame)`."""

    def __init__(self, device: torch.device | str, slots: int = 3,
                 check: Callable[[], None] = lambda: None) -> None:
        self.device = torch.device(device)
        self.cuda = self.device.type == "cuda"
        self._free: queue.Queue[int] = queue.Queue()
        for slot in range(slots):
            self._free.put(slot)
        self._pinned: list[dict[str, torch.Tensor]] = [{} for _ in range(slots)]
        self._check = check        # raises when the consumer has failed (it would never give a slot back)

    def _slot(self) -> int:
        while True:
            try:
                return self._free.get(timeout=0.5)
            except queue.Empty:
                self._check()

    def take(self, out, signals=None) -> HostFrame:
        """The outputs of `out` (a StepOutput) and the policy's `signals` (a FrameSignals or None) on the host."""
        slot = self._slot()
        tensors = {name: getattr(out, name).detach() for name in OUTPUTS}
        sig = None if signals is None else {"s_cam": signals.s_cam, "s_geo": signals.s_geo,
                                            **{n: getattr(signals, n).detach() for n in SIGNALS}}
        if not self.cuda:
            return HostFrame(slot, out.frame_index, out.patch_size, {k: v.cpu() for k, v in tensors.items()},
                             None if sig is None else {k: v.cpu() if torch.is_tensor(v) else v for k, v in sig.items()})
        pinned = self._pinned[slot]
        sources = {**tensors, **({f"sig.{n}": sig[n] for n in SIGNALS} if sig else {})}
        host: dict[str, torch.Tensor] = {}
        for name, src in sources.items():
            buf = pinned.get(name)
            if buf is None or buf.shape != src.shape or buf.dtype != src.dtype:
                buf = pinned[name] = torch.empty(src.shape, dtype=src.dtype, pin_memory=True)
            host[name] = buf.copy_(src, non_blocking=True)
        event = torch.cuda.Event()
        event.record()
        if sig is not None:
            sig = {**{k: sig[k] for k in ("s_cam", "s_geo")}, **{n: host.pop(f"sig.{n}") for n in SIGNALS}}
        return HostFrame(slot, out.frame_index, out.patch_size, host, sig, ready=event.synchronize)

    def upload(self, image: torch.Tensor) -> torch.Tensor:
        """The next input frame on the device. On CUDA through page-locked memory without blocking: a copy
        from pageable memory would make the host wait until the stream had finished every queued kernel,
        the previous step's included. (PyTorch's pinned-memory cache keeps the source until the copy ran.)"""
        if not self.cuda:
            return image
        return image.pin_memory().to(self.device, non_blocking=True)

    def give_back(self, frame: HostFrame) -> None:
        self._free.put(frame.slot)


__all__ = ["HostFrame", "HostFrames", "StepTimer", "OUTPUTS", "SIGNALS"]
