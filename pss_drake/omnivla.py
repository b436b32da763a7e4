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
"image_size": [h, w], "step": N}``."""


class OmniVlaUnavailable(RuntimeError):
    """No usable OmniVLA checkpoint: the method cannot run (its rows say so)."""


class WaypointModel(Protocol):
    """What the controller needs of a model: 8 waypoints ``(8, 4)`` from one RGB image
    ``(h, w, 3) uint8``, the goal features (:func:`goal_features`) and the instruction."""

    name: str

    def predict(self, rgb: np.ndarray, goal: np.ndarray, instruction: str) -> np.ndarray: ...


class ExportedOmniVla:
    """An OmniVLA model exported with ``torch.export`` (``.pt2``): ``forward(image, goal) ->
    waypoints`` with ``image`` (1, 3, h, w) float in [0, 1], ``goal`` (1, 4), ``waypoints``
    (1, 8, 4). The instruction is fixed at export (the benchmark's one); it is checked, not
    fed."""

    def __init__(self, module, image_size: tuple[int, int], name: str) -> None:
        self.module = module
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.name = name

    def predict(self, rgb: np.ndarray, goal: np.ndarray, instruction: str) -> np.ndarray:
        import torch

        if instruction != INSTRUCTION:
            raise ValueError(f"this export was made for the instruction {INSTRUCTION!r}")
        image = torch.from_numpy(np.array(rgb, dtype=np.uint8)).permute(2, 0, 1)[None].float() / 255
        image = torch.nn.functional.interpolate(
            image, size=self.image_size, mode="bilinear", align_corners=False
        )
        with torch.no_grad():
            out = self.module(image, torch.as_tensor(goal, dtype=torch.float32)[None])
        return np.asarray(out, dtype=float).reshape(N_WAYPOINTS, 4)


def load_omnivla(path: str | Path | None = None) -> WaypointModel:
    """The OmniVLA model of a local checkpoint directory (``path``, else
    ``$PSS_DRAKE_OMNIVLA``), offline. Raises :class:`OmniVlaUnavailable` saying why when
    there is none or it cannot run here.

    Supported: ``variant: "edge"`` exported with ``torch.export`` (:class:`ExportedOmniVla`).
    ``variant: "original"`` (OpenVLA-based, ~7.5 B parameters, a forked transformers and
    ~15 GB of GPU memory) is refused on this code path.
    """
    import os

    where = path if path is not None else os.environ.get(CHECKPOINT_ENV)
    if not where:
        raise OmniVlaUnavailable(
            f"no OmniVLA checkpoint: pass a directory or set {CHECKPOINT_ENV}=DIR (a directory "
            f"with {MANIFEST} and the exported weights)"
        )
    directory = Path(where)
    manifest = directory / MANIFEST
    if not manifest.is_file():
        raise OmniVlaUnavailable(f"{directory}: no {MANIFEST} describing the checkpoint")
    try:
        info = json.loads(manifest.read_text())
        variant = info["variant"]
        weights = directory / info["weights"]
        image_size = tuple(info.get("image_size", (96, 96)))
    except (json.JSONDecodeError, KeyError, TypeError) as error:
        raise OmniVlaUnavailable(f"{manifest}: malformed ({error})") from None
    if variant == "original":
        raise OmniVlaUnavailable(
            "OmniVLA-original (OpenVLA, ~7.5 B parameters) needs its forked transformers and "
            "a ~15 GB GPU; this build runs OmniVLA-edge exported with torch.export"
        )
    if variant != "edge":
        raise OmniVlaUnavailable(f"{manifest}: unknown variant {variant!r} (edge, original)")
    if not weights.is_file():
        raise OmniVlaUnavailable(f"{directory}: weights {weights.name} missing")
    try:
        import torch
    except ImportError as error:
        raise OmniVlaUnavailable(f"OmniVLA needs torch (the vlm extra): {error}") from None
    try:
        module = torch.export.load(str(weights)).module()
    except Exception as error:  # noqa: BLE001 - any load failure means unavailable
        raise OmniVlaUnavailable(f"{weights}: cannot be loaded ({error})") from None
    step = info.get("step")
    name = f"omnivla-edge{'' if step is None else f'@{step}'}"
    return ExportedOmniVla(module, image_size, name)
