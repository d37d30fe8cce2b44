"""Figures of a shard set (`cage data inspect`): a window's inputs as the network receives them, and an
episode's actions with the windows cut from them.

matplotlib's object-oriented API on the Agg canvas (no pyplot state, no display); each function returns
PNG bytes.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import torch
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from cage.data.actions import rot6d_to_matrix
from cage.data.spec import DataSpec
from cage.utils import figure_png

WINDOW_COLORS = ("#4c72b0", "#dd8452")
DIMENSION_NAMES = ("x", "y", "z", "r1", "r2", "r3", "r4", "r5", "r6", "width")  # of a 10-D pose


def plot_window_inputs(views: Mapping[str, Sequence[torch.Tensor]], spec: DataSpec, title: str) -> bytes:
    """A contact sheet: one row per camera and observation frame, one column per variant.

    Args:
        views: camera -> [the centre crop (validation and inference), then augmented draws], each uint8
            (T_o, 3, S, S), exactly as the data module serves them.
        spec: the spec they were served for (titles: T_o, sizes).
        title: the figure's title.
    """
    cameras = list(views)
    columns = len(views[cameras[0]])
    rows = [(camera, k) for camera in cameras for k in range(spec.obs_horizon)]
    figure = Figure(figsize=(max(1.6 * columns + 0.6, 6.0), 1.6 * len(rows) + 0.8), layout="constrained")
    FigureCanvasAgg(figure)
    axes = figure.subplots(len(rows), columns, squeeze=False)
    for r, (camera, k) in enumerate(rows):
        for c in range(columns):
            ax = axes[r, c]
            ax.imshow(views[camera][c][k].permute(1, 2, 0).numpy(), interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title("centre crop" if c == 0 else f"augmented {c}", fontsize=8)
            if c == 0:
                offset = k - spec.obs_horizon + 1
                ax.set_ylabel(f"{camera}\nt{offset:+d}" if offset else f"{camera}\nt (now)", fontsize=8)
    figure.suptitle(
        f"{title}: {spec.image_size} px crops of {spec.resize_size} px frames, T_o = {spec.obs_horizon}",
        fontsize=9,
    )
    return figure_png(figure)


def plot_action_windows(
    proprio: np.ndarray, action: np.ndarray, chunks: np.ndarray, action_horizon: int, title: str
) -> bytes:
    """An episode's commanded actions with every T_a-th window, physical on top and normalized below.

    Args:
        proprio: (T, 10) measured poses (the windows' references).
        action: (T, 10) commanded poses.
        chunks: (T, T_a, 10) the normalized action chunk of the window at each frame.
        action_horizon: T_a.
        title: the figure's title.
    """
    num_frames = len(action)
    frames = np.arange(num_frames)
    rotation = rot6d_to_matrix(torch.as_tensor(action[:, 3:9], dtype=torch.float64)).numpy()
    angles = np.degrees(_euler_from_first(rotation))  # (T, 3) roll / pitch / yaw relative to frame 0
    figure = Figure(figsize=(12.0, 6.0), layout="constrained")
    FigureCanvasAgg(figure)
    axes = figure.subplots(2, 3, sharex=True)
    physical = (
        ("xyz (m)", action[:, :3], ("x", "y", "z")),
        ("rotation from frame 0 (deg)", angles, ("roll", "pitch", "yaw")),
        ("width (m)", action[:, 9:10], ("width",)),
    )
    anchors = range(0, num_frames, action_horizon)
    for ax, (label, values, names) in zip(axes[0], physical, strict=True):
        for w, t in enumerate(anchors):
            ax.axvspan(
                t, min(t + action_horizon, num_frames) - 1, color=WINDOW_COLORS[w % 2], alpha=0.12, lw=0
            )
        for i, name in enumerate(names):
            ax.plot(frames, values[:, i], lw=1.2, label=name)
        ax.set_ylabel(label)
        ax.legend(fontsize=7, loc="best")
        ax.grid(alpha=0.3)
    normalized = (
        ("x y z, normalized", (0, 1, 2)),
        ("rot6d, normalized", tuple(range(3, 9))),
        ("width, normalized", (9,)),
    )
    for ax, (label, dims) in zip(axes[1], normalized, strict=True):
        for w, t in enumerate(anchors):
            steps = np.arange(t, t + action_horizon)
            for d in dims:
                ax.plot(steps, chunks[t, :, d], color=f"C{dims.index(d)}", lw=1.0, alpha=0.8,
                        label=DIMENSION_NAMES[d] if w == 0 else None)  # fmt: skip
            ax.axvline(t, color="black", lw=0.5, alpha=0.4)
        ax.axhline(1.0, color="red", lw=0.8, ls="--")
        ax.axhline(-1.0, color="red", lw=0.8, ls="--", label="clip range")
        ax.set_ylabel(label)
        ax.set_xlabel("frame (windows start at the black lines)")
        ax.legend(fontsize=7, loc="best", ncols=2)
        ax.grid(alpha=0.3)
    figure.suptitle(title, fontsize=9)
    return figure_png(figure)


def _euler_from_first(rotation: np.ndarray) -> np.ndarray:
    """(T, 3, 3) rotations -> (T, 3) roll, pitch, yaw (radians, xyz extrinsic) of R_0^T R_t."""
    relative = np.einsum("ji,tjk->tik", rotation[0], rotation)
    roll = np.arctan2(relative[:, 2, 1], relative[:, 2, 2])
    pitch = np.arcsin(np.clip(-relative[:, 2, 0], -1.0, 1.0))
    yaw = np.arctan2(relative[:, 1, 0], relative[:, 0, 0])
    return np.stack([roll, pitch, yaw], axis=1)
