"""Bird's-eye pictures of scene tensors (caps_rl.sim.scene, ego frame): the W&B scene panels, the
cluster gallery and the probe's figures draw with these. Matplotlib is imported on first use."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from caps_rl.sim.contract import EGO_LENGTH_M, EGO_WIDTH_M

IMAGE_INCHES = 2.4  # [in] side of one bird's-eye panel
IMAGE_DPI = 64
VIEW_BEHIND_M = 20.0  # [m] bird's-eye window behind the ego
VIEW_AHEAD_M = 70.0  # [m] ... ahead of it
VIEW_SIDE_M = 22.0  # [m] ... to each side


def _box(
    ax, x: float, y: float, cos_h: float, sin_h: float, length: float, width: float, **kw
) -> None:
    from matplotlib.patches import Polygon

    dx, dy = np.array([cos_h, sin_h]), np.array([-sin_h, cos_h])
    hl, hw = length / 2.0, width / 2.0
    c = np.array([x, y])
    corners = [
        c + hl * dx + hw * dy,
        c + hl * dx - hw * dy,
        c - hl * dx - hw * dy,
        c - hl * dx + hw * dy,
    ]
    ax.add_patch(Polygon(corners, closed=True, **kw))


def draw_scene(ax, td, plan=None, title: str | None = None) -> None:
    """One panel: map (grey, route lanes darker), route (dotted), agents, ego, expert plan, ``plan``."""

    def arr(key):
        return np.asarray(td.get(key).detach().cpu().numpy()) if key in td.keys() else None

    poly, poly_mask = arr("map"), arr("map_mask")
    if poly is not None and poly_mask is not None:
        for m in range(poly.shape[0]):
            pts = poly[m][poly_mask[m]]
            if len(pts) < 2:
                continue
            on_route = bool(pts[:, 4].max() > 0.5) if pts.shape[1] > 4 else False
            ax.plot(pts[:, 0], pts[:, 1], color="0.45" if on_route else "0.78", lw=0.8, zorder=1)
    route, route_mask = arr("route"), arr("route_mask")
    if route is not None and route_mask is not None and route_mask.any():
        r = route[route_mask]
        ax.plot(r[:, 0], r[:, 1], ":", color="tab:purple", lw=1.0, zorder=2)
    agents, amask = arr("agents_past"), arr("agents_mask")
    if agents is not None and amask is not None:
        for a in np.flatnonzero(amask):
            x, y, c, s, _v, length, width, _is_veh, is_static = agents[a, -1, :9]
            color = "tab:red" if is_static > 0.5 else "tab:blue"
            _box(
                ax, x, y, c, s, max(length, 0.5), max(width, 0.5), color=color, alpha=0.8, zorder=3
            )
    _box(ax, 0.0, 0.0, 1.0, 0.0, EGO_LENGTH_M, EGO_WIDTH_M, color="tab:green", zorder=4)
    expert = arr("expert_plan")
    if expert is not None:
        ax.plot(expert[:, 0], expert[:, 1], "-", color="tab:orange", lw=1.4, zorder=5)
    if plan is not None:
        p = np.asarray(plan.detach().cpu().numpy() if hasattr(plan, "detach") else plan)
        ax.plot(p[:, 0], p[:, 1], "--", color="black", lw=1.2, zorder=6)
    ax.set_xlim(-VIEW_BEHIND_M, VIEW_AHEAD_M)
    ax.set_ylim(
        VIEW_SIDE_M, -VIEW_SIDE_M
    )  # +y is the driver's right: draw it downwards, as highway-env
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    if title:
        ax.set_title(title, fontsize=6)


def render_scenes(
    scenes: Sequence[Any], plans: Sequence[Any] | None = None, titles: Sequence[str] | None = None
) -> np.ndarray:
    """Bird's-eye panels of scene TensorDicts side by side -> RGB uint8 ``[H, W, 3]``.

    Ego green at the origin heading right, vehicles blue, static objects red, map grey (route lanes
    darker), route dotted, the expert's plan orange, ``plans`` (e.g. the learner's) dashed black.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    n = max(1, len(scenes))
    fig = Figure(figsize=(IMAGE_INCHES * n * 1.6, IMAGE_INCHES), dpi=IMAGE_DPI)
    axes = fig.subplots(1, n, squeeze=False)[0]
    for i, ax in enumerate(axes):
        if i < len(scenes):
            draw_scene(
                ax,
                scenes[i],
                plans[i] if plans is not None else None,
                titles[i] if titles is not None else None,
            )
        else:
            ax.axis("off")
    fig.tight_layout(pad=0.2)
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    img = np.asarray(canvas.buffer_rgba())[..., :3].copy()
    return img


def render_scene(scene, plan=None, title: str | None = None) -> np.ndarray:
    """One scene TensorDict -> RGB uint8 image (see ``render_scenes``)."""
    return render_scenes(
        [scene], None if plan is None else [plan], None if title is None else [title]
    )
