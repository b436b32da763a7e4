"""OmniVLA's interface without the model: the goal encoding and the official action decoder.

OmniVLA (the learned navigation baseline) predicts 8 waypoints ``(x, y, cos θ, sin θ)`` in
the robot's frame, x forward, y left, scaled by :data:`WAYPOINT_SCALE` (0.1 m). The official
decoder turns them into a body velocity command:

1. take the fifth waypoint (:data:`WAYPOINT_INDEX`) and undo the scaling: ``dx, dy`` [m];
2. over ``DT = 1/3 s``: ``v = dx / DT``, ``ω = atan(dy / dx) / DT``; if ``dx ≈ dy ≈ 0``:
   ``v = 0``, ``ω = atan2(sin θ, cos θ) / DT``; if only ``dx ≈ 0``: ``v = 0``,
   ``ω = sign(dy) π / (2 DT)``;
3. clip ``v`` to ``[0, 0.5]`` m/s and ``ω`` to ``[-1, 1]`` rad/s;
4. rescale so ``v ≤ 0.3`` m/s and ``|ω| ≤ 0.3`` rad/s, keeping ``v / ω`` (the turning
   radius).

The goal is given relative to the robot as ``[Δy / 0.1, -Δx / 0.1, cos Δψ, sin Δψ]`` in the
model's convention, its radius clipped to :data:`GOAL_CLIP` (30 m).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Protocol

import numpy as np

INSTRUCTION = "move toward the specified goal while avoiding obstacles"
"""The language prompt of the benchmark."""
N_WAYPOINTS = 8
WAYPOINT_SCALE = 0.1
"""Waypoints are predicted in units of 0.1 m."""
WAYPOINT_INDEX = 4
"""The decoder acts on the fifth waypoint."""
DT = 1.0 / 3.0
"""The decoder's time step, s (inference at 3 Hz)."""
V_CLIP = (0.0, 0.5)
W_CLIP = (-1.0, 1.0)
V_MAX = 0.3
"""Forward speed limit after rescaling, m/s."""
W_MAX = 0.3
"""Yaw rate limit after rescaling, rad/s."""
GOAL_CLIP = 30.0
"""The goal's distance is clipped to this, m."""
ZERO = 1e-6
"""A waypoint coordinate this small (m) counts as zero."""


def decode(waypoints: np.ndarray) -> tuple[float, float]:
    """The body command ``(v m/s, ω rad/s)`` of one prediction ``(8, 4)`` (see the module
    docstring). Raises ValueError for a wrong shape or non-finite values."""
    wp = np.asarray(waypoints, dtype=float)
    if wp.shape != (N_WAYPOINTS, 4):
        raise ValueError(f"OmniVLA waypoints must be ({N_WAYPOINTS}, 4), got {wp.shape}")
    if not np.all(np.isfinite(wp)):
        raise ValueError("OmniVLA waypoints contain non-finite values")
    dx, dy, cos_t, sin_t = wp[WAYPOINT_INDEX]
    dx, dy = dx * WAYPOINT_SCALE, dy * WAYPOINT_SCALE
    if abs(dx) < ZERO and abs(dy) < ZERO:
        v, w = 0.0, math.atan2(sin_t, cos_t) / DT
    elif abs(dx) < ZERO:
        v, w = 0.0, math.copysign(math.pi / (2.0 * DT), dy)
    else:
        v, w = dx / DT, math.atan(dy / dx) / DT
    v = float(np.clip(v, *V_CLIP))
    w = float(np.clip(w, *W_CLIP))
    scale = max(1.0, v / V_MAX, abs(w) / W_MAX)
    return v / scale, w / scale


def goal_features(robot_xy, robot_yaw: float, goal_xy, goal_yaw: float = 0.0) -> np.ndarray:
    """The goal input ``[Δy/0.1, -Δx/0.1, cos Δψ, sin Δψ]`` (4,) of a goal pose seen from the
    robot (world-frame positions [m], yaws [rad]); ``Δx`` forward, ``Δy`` left in the robot's
    frame, the distance clipped to :data:`GOAL_CLIP`."""
    d = np.asarray(goal_xy, dtype=float) - np.asarray(robot_xy, dtype=float)
    c, s = math.cos(robot_yaw), math.sin(robot_yaw)
    dx, dy = c * d[0] + s * d[1], -s * d[0] + c * d[1]
    r = math.hypot(dx, dy)
    if r > GOAL_CLIP:
        dx, dy = dx * GOAL_CLIP / r, dy * GOAL_CLIP / r
    dpsi = goal_yaw - robot_yaw
    return np.array(
        [dy / WAYPOINT_SCALE, -dx / WAYPOINT_SCALE, math.cos(dpsi), math.sin(dpsi)], dtype=float
    )


# ----------------------------------------------------------------------------- models

CHECKPOINT_ENV = "PSS_DRAKE_OMNIVLA"
"""Environment variable naming the local OmniVLA checkpoint directory."""
MANIFEST = "omnivla.json"
"""The checkpoint directory's description: ``{"variant": "edge", "weights": FILE,
"image_size": [h, w], "step": N}``; FILE is a self-contained ONNX model in the directory."""
WEIGHTS_SUFFIX = ".onnx"
CODE_FORMATS = {
    b"PK\x03\x04": "a zip archive (torch.save, torch.export .pt2)",
    b"\x80": "a Python pickle",
}
"""Leading bytes of weight files whose loading can run code from the file, refused."""
MAX_WEIGHTS_BYTES = 2 * 1024**3
"""Largest weights file read (a self-contained ONNX model is at most 2 GB)."""


class OmniVlaUnavailable(RuntimeError):
    """No usable OmniVLA checkpoint: the method cannot run (its rows say so)."""


class WaypointModel(Protocol):
    """What the controller needs of a model: 8 waypoints ``(8, 4)`` from one RGB image
    ``(h, w, 3) uint8``, the goal features (:func:`goal_features`) and the instruction."""

    name: str

    def predict(self, rgb: np.ndarray, goal: np.ndarray, instruction: str) -> np.ndarray: ...


class OnnxOmniVla:
    """OmniVLA-edge exported to ONNX: ``(image, goal) -> waypoints`` with ``image``
    (1, 3, h, w) float32 in [0, 1], ``goal`` (1, 4), ``waypoints`` (1, 8, 4), run by
    onnxruntime on the CPU. The instruction is fixed at export (the benchmark's one); it is
    checked, not fed."""

    def __init__(self, session, image_size: tuple[int, int], name: str) -> None:
        inputs = session.get_inputs()
        if len(inputs) != 2:
            raise ValueError(f"expected two inputs (image, goal), got {len(inputs)}")
        self._session = session
        self._image, self._goal = (i.name for i in inputs)
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.name = name

    def predict(self, rgb: np.ndarray, goal: np.ndarray, instruction: str) -> np.ndarray:
        import cv2

        if instruction != INSTRUCTION:
            raise ValueError(f"this export was made for the instruction {INSTRUCTION!r}")
        h, w = self.image_size
        image = cv2.resize(np.asarray(rgb, dtype=np.uint8), (w, h), interpolation=cv2.INTER_LINEAR)
        image = (image.astype(np.float32) / 255.0).transpose(2, 0, 1)[None]
        feed = {self._image: image, self._goal: np.asarray(goal, dtype=np.float32)[None]}
        (out,) = self._session.run(None, feed)
        return np.asarray(out, dtype=float).reshape(N_WAYPOINTS, 4)


def _weights_path(directory: Path, name) -> Path:
    """The manifest's weights file, which must lie inside the checkpoint directory (links
    resolved) and be an ONNX model; :class:`OmniVlaUnavailable` saying why not."""
    if not isinstance(name, str) or not name:
        raise OmniVlaUnavailable(f"{directory / MANIFEST}: weights must be a file name")
    root = directory.resolve()
    weights = (directory / name).resolve()
    if not weights.is_relative_to(root):
        raise OmniVlaUnavailable(
            f"{directory / MANIFEST}: weights {name!r} lie outside the checkpoint directory;"
            " every file of a checkpoint must be inside it"
        )
    if not weights.is_file():
        raise OmniVlaUnavailable(f"{directory}: weights {name} missing")
    with open(weights, "rb") as f:
        head = f.read(4)
    kind = next((what for magic, what in CODE_FORMATS.items() if head.startswith(magic)), None)
    if kind is not None or weights.suffix != WEIGHTS_SUFFIX:
        found = kind or f"a {weights.suffix or 'suffix-less'} file"
        raise OmniVlaUnavailable(
            f"{weights}: {found}; OmniVLA weights are read only from a self-contained ONNX"
            " model (.onnx), which runs no code when loaded. torch.save and torch.export"
            " files can run code from the file: export the model with torch.onnx.export"
        )
    if weights.stat().st_size > MAX_WEIGHTS_BYTES:
        raise OmniVlaUnavailable(f"{weights}: larger than {MAX_WEIGHTS_BYTES} bytes")
    return weights


def load_omnivla(path: str | Path | None = None) -> WaypointModel:
    """The OmniVLA model of a local checkpoint directory (``path``, else
    ``$PSS_DRAKE_OMNIVLA``), offline. Raises :class:`OmniVlaUnavailable` saying why when
    there is none or it cannot run here.

    Supported: ``variant: "edge"`` exported to a self-contained ONNX model
    (:class:`OnnxOmniVla`), read from its bytes, so it cannot reach files outside the
    directory; pickle-based and ``torch.export`` files are refused (loading them can run
    code). ``variant: "original"`` (OpenVLA-based, ~7.5 B parameters, a forked transformers
    and ~15 GB of GPU memory) is refused on this code path.
    """
    import os

    where = path if path is not None else os.environ.get(CHECKPOINT_ENV)
    if not where:
        raise OmniVlaUnavailable(
            f"no OmniVLA checkpoint: pass a directory or set {CHECKPOINT_ENV}=DIR (a directory "
            f"with {MANIFEST} and the model exported to ONNX)"
        )
    directory = Path(where)
    manifest = directory / MANIFEST
    if not manifest.is_file():
        raise OmniVlaUnavailable(f"{directory}: no {MANIFEST} describing the checkpoint")
    try:
        info = json.loads(manifest.read_text())
        variant = info["variant"]
        weights_name = info["weights"]
        image_size = tuple(int(v) for v in info.get("image_size", (96, 96)))
    except (json.JSONDecodeError, KeyError, TypeError, ValueError, AttributeError) as error:
        raise OmniVlaUnavailable(f"{manifest}: malformed ({error})") from None
    if variant == "original":
        raise OmniVlaUnavailable(
            "OmniVLA-original (OpenVLA, ~7.5 B parameters) needs its forked transformers and "
            "a ~15 GB GPU; this build runs OmniVLA-edge exported to ONNX"
        )
    if variant != "edge":
        raise OmniVlaUnavailable(f"{manifest}: unknown variant {variant!r} (edge, original)")
    if len(image_size) != 2 or min(image_size) < 1:
        raise OmniVlaUnavailable(f"{manifest}: image_size must be [h, w], got {image_size}")
    weights = _weights_path(directory, weights_name)
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.inter_op_num_threads = 1
    try:
        session = ort.InferenceSession(
            weights.read_bytes(), options, providers=["CPUExecutionProvider"]
        )
        model = OnnxOmniVla(session, image_size, "")
    except Exception as error:  # noqa: BLE001 - any load failure means unavailable
        raise OmniVlaUnavailable(f"{weights}: cannot be loaded ({error})") from None
    step = info.get("step")
    model.name = f"omnivla-edge{'' if step is None else f'@{step}'}"
    return model
