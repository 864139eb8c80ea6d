"""The pipeline over a sequence: frames -> (prefetched) normal flow and what it alone gives -> frontend ->
backend -> final poses, in order, one per frame (:class:`PoseStream`).

A pose is handed out once the backend will not change it again (a fixed lag: at once for per-pair step
lengths, after the window has moved past it for ``scale=window``). :meth:`PoseStream.state` is a JSON-ready
snapshot from which a new stream continues with the same output, so a killed run can resume.
"""

from __future__ import annotations

import contextlib
import time
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass

from nfvo.errors import InputError
from nfvo.pipeline.backend import make_backend
from nfvo.pipeline.config import TrackConfig
from nfvo.pipeline.frontend import Frontend
from nfvo.pipeline.pair import FramePose

# pairs whose flow is computed ahead, each in a thread of its own: with one, a frame whose flow costs more than
# its solve (KITTI's wide frames) left the solving thread waiting; two keep both cores of a 2-core machine busy
PREFETCH_PAIRS = 2


@dataclass
class StreamState:
    """Where a stream stands: the newest frame that entered it (``last_index``, -1 before the first) and the
    frontend's and backend's memories (JSON-ready dicts)."""

    last_index: int
    frontend: dict
    backend: dict

    def to_dict(self) -> dict:
        return {"last_index": self.last_index, "frontend": self.frontend, "backend": self.backend}

    @classmethod
    def from_dict(cls, d: dict) -> StreamState:
        return cls(int(d["last_index"]), d["frontend"], d["backend"])


@contextlib.contextmanager
def compute_threads(count: int):
    """torch's intra-op threads and the BLAS pools of NumPy/SciPy set to ``count`` for the duration (restored
    after). The BLAS pool matters as much: OpenBLAS's idle threads spin after each call of the window's solve,
    and on 2 cores they took the time of the flow thread and the layer (P000, 1 thread: 7.3 fps with the pool at
    its default, 10.1 with it at 1)."""
    import torch
    from threadpoolctl import threadpool_limits

    old = torch.get_num_threads()
    torch.set_num_threads(count)
    try:
        with threadpool_limits(limits=count, user_api="blas"):
            yield
    finally:
        torch.set_num_threads(old)


class PoseStream:
    """Iterate to get :class:`~nfvo.pipeline.backend.FramePose` objects, one per frame in order.

    Args:
        seq: a :class:`~nfvo.io.sequences.Sequence` (any layout).
        config: the pipeline's settings.
        frontend: a fresh :class:`~nfvo.pipeline.frontend.Frontend` for ``seq.camera`` and ``config`` (built here
            when None).
        state: a :meth:`state` of an earlier stream over the same sequence and settings to continue from.

    ``stage_ms`` sums per-stage milliseconds over the ``pairs`` solved so far.
    """

    def __init__(self, seq, config: TrackConfig, *, frontend: Frontend | None = None,
                 state: StreamState | None = None):
        self.seq, self.config = seq, config
        self.frontend = frontend if frontend is not None else Frontend(seq.camera, config)
        self.backend = make_backend(config, self.frontend.camera, self.frontend.work)
        self.last_index = -1
        if state is not None:
            self.last_index = state.last_index
            self.frontend.restore(state.frontend)
            self.backend.restore(state.backend)
        self.stage_ms: dict[str, float] = {}
        self.pairs = 0
        self._out: deque[FramePose] = deque()

    @property
    def at_checkpoint(self) -> bool:
        """Every pose the stream has produced has been handed out: :meth:`state` continues right after it."""
        return not self._out

    def state(self) -> StreamState:
        return StreamState(self.last_index, self.frontend.state(), self.backend.state())

    def __iter__(self) -> Iterator[FramePose]:
        with contextlib.ExitStack() as stack:
            stack.enter_context(compute_threads(self.config.threads))
            pool = None
            if self.config.prefetch:
                from concurrent.futures import ThreadPoolExecutor

                pool = ThreadPoolExecutor(PREFETCH_PAIRS, thread_name_prefix="nfvo-flow")
                stack.callback(pool.shutdown, wait=True, cancel_futures=True)
            yield from self._run(pool)

    def _run(self, pool) -> Iterator[FramePose]:
        frames = self.seq.frames(depth=self.frontend.flow_method == "groundtruth")
        prev = None
        pending: deque = deque()  # (f0, f1, read_ms, future) of the pairs whose flow is being computed
        ahead = PREFETCH_PAIRS if pool is not None else 0
        clock = time.perf_counter()
        for frame in frames:
            read_ms = 1e3 * (time.perf_counter() - clock)
            if prev is not None and prev.gray.shape != frame.gray.shape:
                raise InputError(f"{frame.path}: frame size {frame.gray.shape[::-1]} differs from "
                                 f"{prev.gray.shape[::-1]}; all frames must have the same size")
            if frame.index >= self.last_index and prev is None:
                if self.last_index < 0:
                    self.last_index = frame.index
                    yield from self._deliver([self.backend.start(frame.index, frame.timestamp)])
                prev = frame
            elif frame.index > self.last_index:
                future = pool.submit(self.frontend.timed_evidence, prev, frame) if pool is not None else None
                pending.append((prev, frame, read_ms, future))
                while len(pending) > ahead:
                    yield from self._process(*pending.popleft())
                prev = frame
            clock = time.perf_counter()
        while pending:
            yield from self._process(*pending.popleft())
        yield from self._deliver(self.backend.flush())

    def _process(self, f0, f1, read_ms: float, future) -> Iterator[FramePose]:
        ms = {"read": read_ms}
        t = time.perf_counter()
        if future is not None:
            evidence, worker_ms = future.result()
            ms.update(worker_ms)
            ms["flow_wait"] = 1e3 * (time.perf_counter() - t)
        else:
            evidence = self.frontend.evidence(f0, f1, ms)
        pair = self.frontend(f0, f1, ms, evidence=evidence)
        t = time.perf_counter()
        poses = self.backend.push(pair, evidence)
        ms["window"] = 1e3 * (time.perf_counter() - t)
        self.last_index = int(f1.index)
        self.pairs += 1
        for k, v in ms.items():
            self.stage_ms[k] = self.stage_ms.get(k, 0.0) + v
        yield from self._deliver(poses)

    def _deliver(self, poses) -> Iterator[FramePose]:
        self._out.extend(poses)
        while self._out:
            yield self._out.popleft()
