"""``uppnet-infer --plot check.png``: a picture to check a registration by eye.

A top-down (x-y) view of the map around the answer, as a grey density image of the map points,
with the scan moved into map coordinates drawn over it, each scan point coloured by its distance
to the nearest map point (3-D). A right answer shows the scan's walls on the map's walls in dark
colours; a wrong one shows bright points off the map's structure. The sensor position and heading
(the scan's x axis) are marked. The title gives the decision, the reason, the inliers, the
confidence (when the result has one), the ICP fitness and the distance statistics.

matplotlib is an optional dependency (``pip install 'uppnet[plot]'``); without it
:func:`require_matplotlib` raises a one-line UppnetError.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from uppnet_runtime.atomic import atomic_write
from uppnet_runtime.errors import UppnetError

PLOT_SUFFIX = ".png"


@dataclass(frozen=True)
class PlotSettings:
    """How the check picture is drawn (lengths in the clouds' own units, e.g. metres).

    margin: the view is the aligned scan's x-y bounding box grown by this on each side.
    map_cell: cell size of the map's density image.
    map_floor_shade / map_shade_percentile: grey of a cell with one map point, and the percentile
        of the occupied cells' log counts that is drawn black (see _map_shade).
    distance_clip: the colour scale of the scan points saturates at this distance to the map.
    close_distance: distance under which a scan point counts as "on the map" in the title.
    max_scan_points: at most this many scan points are drawn (evenly strided), all are measured.
    figure_inches: (width, height) of the figure; dpi: its resolution.
    point_size: marker area of a scan point (points^2); point_alpha: its opacity (the map shows
        through the scan's dense ground rings).
    heading_length: length of the sensor's heading arrow.
    """

    margin: float = 15.0
    map_cell: float = 0.3
    map_floor_shade: float = 0.15
    map_shade_percentile: float = 98.0
    distance_clip: float = 2.0
    close_distance: float = 0.5
    max_scan_points: int = 40000
    figure_inches: tuple[float, float] = (9.0, 8.5)
    dpi: int = 110
    point_size: float = 1.2
    point_alpha: float = 0.8
    heading_length: float = 8.0


def _map_shade(density: np.ndarray, settings: PlotSettings) -> np.ndarray:
    """Grey level in [0, 1] per map cell: 0 where empty, at least ``map_floor_shade`` where
    occupied, growing with log(count) up to the ``map_shade_percentile`` of the occupied cells
    (walls and poles, which stack many points per cell, come out dark; open ground light)."""
    occupied = density > 0
    if not occupied.any():
        return np.zeros_like(density)
    logs = np.log1p(density)
    top = max(float(np.percentile(logs[occupied], settings.map_shade_percentile)), np.log1p(1.0))
    shade = settings.map_floor_shade + (1 - settings.map_floor_shade) * np.minimum(logs / top, 1)
    return np.where(occupied, shade, 0.0)


def require_matplotlib() -> None:
    """Raise a one-line UppnetError when matplotlib cannot be imported."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        raise UppnetError("--plot needs matplotlib, which is not installed "
                          "(pip install 'uppnet[plot]' or pip install matplotlib)") from None


def _title(result, refinement, distances: np.ndarray, settings: PlotSettings, scan_name: str) -> str:
    """Three lines: decision (+ confidence), reason, evidence and distance statistics."""
    decision = "REGISTERED" if result.registered else "NOT REGISTERED"
    confidence = getattr(result, "confidence", None)
    if confidence is not None:
        decision += f"   confidence {float(confidence):.2f}"
    evidence = (f"inliers {result.inlier_count} / {result.num_correspondences} "
                f"(ratio {result.inlier_ratio:.3f}), submap {result.submap_index}")
    if refinement is not None:
        evidence += f", ICP fitness {refinement.fitness_before:.2f} -> {refinement.fitness_after:.2f}"
    close = float(np.mean(distances <= settings.close_distance))
    statistics = (f"scan to map distance: median {np.median(distances):.2f}, "
                  f"{100 * close:.0f}% within {settings.close_distance:g}")
    return f"{scan_name}: {decision}\n{result.reason}\n{evidence}\n{statistics}"


def render_check_plot(path: str | Path, map_points: np.ndarray, scan_points: np.ndarray,
                      transform: np.ndarray, result, refinement=None, scan_name: str = "scan",
                      settings: PlotSettings = PlotSettings()) -> Path:
    """Draw the check picture and write it as PNG (atomically).

    Args:
        path: destination ``.png``.
        map_points: (N, 3) map points (map coordinates).
        scan_points: (Q, 3) scan points (scan coordinates).
        transform: (4, 4) scan -> map (the answer).
        result: the RegistrationResult (``registered``, ``reason``, ``inlier_count``,
            ``num_correspondences``, ``inlier_ratio``, ``submap_index``; ``confidence`` when it
            has one).
        refinement: the IcpReport, or None.
        scan_name: shown in the title.
        settings: PlotSettings.

    Returns:
        the written path.
    """
    require_matplotlib()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    transform = np.asarray(transform, dtype=np.float64)
    aligned = np.asarray(scan_points, np.float64) @ transform[:3, :3].T + transform[:3, 3]
    low = aligned[:, :2].min(axis=0) - settings.margin
    high = aligned[:, :2].max(axis=0) + settings.margin
    window, distances = _map_window(np.asarray(map_points, np.float64), aligned, low, high)

    figure, axes = plt.subplots(figsize=settings.figure_inches, dpi=settings.dpi)
    _draw_map(axes, window, low, high, settings)
    _draw_scan(figure, axes, aligned, distances, settings)
    _draw_sensor(axes, transform, settings)
    axes.set_xlim(low[0], high[0])
    axes.set_ylim(low[1], high[1])
    axes.set_aspect("equal")
    axes.set_xlabel("map x")
    axes.set_ylabel("map y")
    axes.set_title(_title(result, refinement, distances, settings, scan_name), fontsize=9,
                   loc="left")
    figure.tight_layout()
    with atomic_write(path) as handle:
        figure.savefig(handle, format="png")
    plt.close(figure)
    return path


def _map_window(map_points: np.ndarray, aligned: np.ndarray, low: np.ndarray,
                high: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The map points (N, 3) whose x-y lies in the view [low, high], and each aligned scan
    point's (Q, 3) distance to the nearest of them (inf when the view holds none)."""
    inside = np.all((map_points[:, :2] >= low) & (map_points[:, :2] <= high), axis=1)
    window = map_points[inside]
    if window.shape[0]:
        distances, _ = cKDTree(window).query(aligned, k=1)
    else:
        distances = np.full(aligned.shape[0], np.inf)
    return window, distances


def _draw_map(axes, window: np.ndarray, low: np.ndarray, high: np.ndarray,
              settings: PlotSettings) -> None:
    """The map points in the view as a grey density image (``_map_shade``)."""
    bins = np.maximum(np.ceil((high - low) / settings.map_cell).astype(int), 1)
    density, x_edges, y_edges = np.histogram2d(window[:, 0], window[:, 1], bins=bins,
                                               range=[[low[0], high[0]], [low[1], high[1]]])
    axes.imshow(_map_shade(density, settings).T, origin="lower", cmap="Greys", vmin=0.0,
                vmax=1.0, interpolation="nearest",
                extent=(x_edges[0], x_edges[-1], y_edges[0], y_edges[-1]))


def _draw_scan(figure, axes, aligned: np.ndarray, distances: np.ndarray,
               settings: PlotSettings) -> None:
    """At most ``max_scan_points`` aligned scan points, coloured by their distance to the map
    (far, bright points on top), with the colour bar."""
    stride = max(1, int(np.ceil(aligned.shape[0] / settings.max_scan_points)))
    shown = slice(None, None, stride)
    clipped = np.minimum(distances, settings.distance_clip)
    order = np.argsort(clipped[shown])  # far (bright) points on top
    drawn = aligned[shown][order]
    scatter = axes.scatter(drawn[:, 0], drawn[:, 1], c=clipped[shown][order], s=settings.point_size,
                           cmap="plasma", vmin=0.0, vmax=settings.distance_clip, linewidths=0,
                           alpha=settings.point_alpha)
    colourbar = figure.colorbar(scatter, ax=axes, fraction=0.046, pad=0.02)
    colourbar.set_label(f"scan point to nearest map point (clipped at {settings.distance_clip:g})")


def _draw_sensor(axes, transform: np.ndarray, settings: PlotSettings) -> None:
    """The sensor's position and heading (the scan's x axis) in the map, and the legend."""
    origin = transform[:3, 3]
    heading = transform[:3, 0] * settings.heading_length
    axes.annotate("", xy=(origin[0] + heading[0], origin[1] + heading[1]),
                  xytext=(origin[0], origin[1]),
                  arrowprops={"arrowstyle": "-|>", "color": "tab:cyan", "lw": 2})
    axes.plot(origin[0], origin[1], marker="*", color="tab:cyan", markersize=14,
              markeredgecolor="black", linestyle="none", label="sensor (heading: scan x axis)")
    axes.legend(loc="upper right", fontsize=8, framealpha=0.8)
