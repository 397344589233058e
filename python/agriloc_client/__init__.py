"""agriloc_client: read agriloc's fused pose from Python, zero copy, over iceoryx2.

The ctypes structures are not written here: at import of a client they are generated from the
Rust types by the agriloc binary (``agriloc layout fusion/pose --python``, the same layout the
MCAP logger records), so they always match the pipeline that is running. The services are
opened with the pipeline's own QoS, taken from the same output.

    from agriloc_client import PoseClient
    client = PoseClient(ns="agriloc")
    pose = client.wait_pose(timeout_s=0.1)
    if pose is not None and pose.valid:
        steer(pose.x_m, pose.y_m, pose.heading_rad)

Needs the PyPI package ``iceoryx2==0.10.0`` (the version of the pipeline's iceoryx2 crate).
"""

import ctypes
import os
import shutil
import subprocess
import time
import types
from pathlib import Path
from typing import Optional

try:
    import iceoryx2 as iox2
except ImportError as e:  # pragma: no cover - the message is the point
    raise ImportError(
        "agriloc_client needs the iceoryx2 Python package of the pipeline's version: "
        "python3 -m pip install iceoryx2==0.10.0"
    ) from e

__all__ = ["PoseClient", "Pose", "load_types", "find_agriloc"]


def find_agriloc(agriloc: Optional[str] = None) -> str:
    """The agriloc binary: the argument, $AGRILOC_BIN, `agriloc` on PATH, or this checkout's
    target/release/agriloc."""
    candidates = [agriloc, os.environ.get("AGRILOC_BIN"), shutil.which("agriloc")]
    candidates.append(str(Path(__file__).resolve().parents[2] / "target" / "release" / "agriloc"))
    for c in candidates:
        if c and Path(c).is_file() and os.access(c, os.X_OK):
            return c
    raise FileNotFoundError(
        "agriloc binary not found: pass agriloc=..., set AGRILOC_BIN, put it on PATH, or "
        "`cargo build --release --bin agriloc` in the repository"
    )


def load_types(service: str = "fusion/pose", agriloc: Optional[str] = None) -> types.ModuleType:
    """Generates the ctypes module of `service` from the Rust types (`agriloc layout --python`)."""
    exe = find_agriloc(agriloc)
    out = subprocess.run(
        [exe, "layout", service, "--python"], capture_output=True, text=True, check=False
    )
    if out.returncode != 0:
        raise RuntimeError(f"{exe} layout {service} --python failed: {out.stderr.strip()}")
    mod = types.ModuleType(f"agriloc_types_{service.replace('/', '_')}")
    exec(compile(out.stdout, f"<agriloc layout {service} --python>", "exec"), mod.__dict__)
    return mod


class Pose:
    """The newest pose as it lies in shared memory (no copy), with its age and flags.

    Attribute access reads the loaned sample in place (`pose.x_m`, `pose.cov[0]`,
    `pose.status.flags`, ...). The view is valid until the client's next call."""

    __slots__ = ("raw", "age_s", "since_publish_s", "received", "_flags")

    def __init__(self, raw, age_s: float, since_publish_s: float, received: int, flags):
        self.raw = raw
        self.age_s = age_s
        self.since_publish_s = since_publish_s
        self.received = received
        self._flags = flags

    def __getattr__(self, name):
        return getattr(self.raw, name)

    @property
    def valid(self) -> bool:
        """Fusion vouches for the pose: MODE_OUTPUT_VALID and INTEGRITY_OK (its error is within
        hpl_m except with probability integrity_risk), and its numbers are finite."""
        r = self.raw
        finite = all(v == v and abs(v) != float("inf") for v in (r.x_m, r.y_m, r.heading_rad))
        need = self._flags.MODE_OUTPUT_VALID | self._flags.INTEGRITY_OK
        return (int(r.status.flags) & need) == need and finite

    @property
    def dead_reckoning(self) -> bool:
        return bool(self.raw.status.flags & self._flags.MODE_DEAD_RECKONING)

    @property
    def flags(self) -> int:
        return int(self.raw.status.flags)


def _monotonic_ns() -> int:
    # CLOCK_MONOTONIC, as every agriloc stamp.
    return time.clock_gettime_ns(time.CLOCK_MONOTONIC)


class PoseClient:
    """Reads `<ns>/fusion/pose` with the pipeline's QoS: latest_pose(), wait_pose(), is_stale()."""

    def __init__(self, ns: Optional[str] = None, agriloc: Optional[str] = None):
        ns = ns or os.environ.get("AGRILOC_NS") or "agriloc"
        self.types = load_types("fusion/pose", agriloc)
        t = self.types
        iox2.set_log_level_from_env_or(iox2.LogLevel.Warn)
        self._node = (
            iox2.NodeBuilder.new()
            .name(iox2.NodeName.new(f"{ns}.guidance-py"))
            .create(iox2.ServiceType.Ipc)
        )
        name = iox2.ServiceName.new(f"{ns}/{t.SERVICE_PATH}")
        q = t.PUBLISH_SUBSCRIBE
        self._service = (
            self._node.service_builder(name)
            .publish_subscribe(t.PAYLOAD)
            .history_size(q["history_size"])
            .subscriber_max_buffer_size(q["subscriber_max_buffer_size"])
            .subscriber_max_borrowed_samples(q["subscriber_max_borrowed_samples"])
            .enable_safe_overflow(q["enable_safe_overflow"])
            .max_publishers(q["max_publishers"])
            .max_subscribers(q["max_subscribers"])
            .max_nodes(q["max_nodes"])
            .open_or_create()
        )
        e = t.EVENT
        self._events = (
            self._node.service_builder(name)
            .event()
            .max_notifiers(e["max_notifiers"])
            .max_listeners(e["max_listeners"])
            .max_nodes(e["max_nodes"])
            .event_id_max_value(e["event_id_max_value"])
            .notifier_created_event(iox2.EventId.new(e["notifier_created_event"]))
            .notifier_dropped_event(iox2.EventId.new(e["notifier_dropped_event"]))
            .notifier_dead_event(iox2.EventId.new(e["notifier_dead_event"]))
            .open_or_create()
        )
        # A queue of one: a controller wants the newest pose only.
        self._sub = self._service.subscriber_builder().buffer_size(1).create()
        self._listener = self._events.listener_builder().create()
        self._sample = None
        self.received = 0

    def _take_newest(self) -> bool:
        got = False
        while True:
            s = self._sub.receive()
            if s is None:
                break
            # The previous loan is released when its sample object goes.
            self._sample = s
            self.received += 1
            got = True
        self._listener.try_wait()
        return got

    def _view(self) -> Optional[Pose]:
        if self._sample is None:
            return None
        raw = self._sample.payload().contents
        now = _monotonic_ns()
        h = raw.header
        return Pose(
            raw,
            max(0, now - h.t_meas_ns) * 1e-9,
            max(0, now - h.t_pub_ns) * 1e-9,
            self.received,
            self.types.FusionStatusFlags,
        )

    def latest_pose(self) -> Optional[Pose]:
        """The newest pose (new or the one held), None before the first. Never blocks."""
        self._take_newest()
        return self._view()

    def wait_pose(self, timeout_s: float) -> Optional[Pose]:
        """Waits up to timeout_s for a pose newer than the one held; None on timeout."""
        deadline = time.monotonic() + timeout_s
        while True:
            if self._take_newest():
                return self._view()
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            self._listener.timed_wait(iox2.Duration.from_secs_f64(left))

    def is_stale(self, max_age_s: float) -> bool:
        """No pose yet, or the newest refers to a time older than max_age_s."""
        v = self._view()
        return v is None or v.age_s > max_age_s

    def close(self) -> None:
        self._sample = None
        for port in ("_sub", "_listener"):
            p = getattr(self, port, None)
            if p is not None:
                p.delete()
                setattr(self, port, None)
