"""Pictures of inference outputs: the top-view plot (PNG, matplotlib's Agg canvas; never a
window), and the small raster pictures that videos and reports are made of (numpy + Pillow):
colour-mapped depth on a fixed scale, depth strips, and a fast top view of a growing trajectory.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

# Fixed depth colour scale for videos and strips: one colour means one distance in every frame
# (a per-frame scale would make the colours flicker). On a log scale every doubling of the
# distance gets the same share of the colours; on an inverse-depth scale, 1-80 m, everything
# beyond 10 m (most of a street) fell into the darkest quarter.
NEAR_M = 2.0
FAR_M = 80.0
ESTIMATE_RGB = (31, 119, 180)  # the colours of plot_top_view: estimate blue, reference red
REFERENCE_RGB = (214, 39, 40)


def new_figure(width: float, height: float):
    """A matplotlib Figure on its own Agg canvas: no pyplot, so no global backend or figure list is touched."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(width, height), dpi=100)
    FigureCanvasAgg(figure)
    return figure


def save_figure(figure, path) -> Path:
    """Write ``figure`` as a PNG at ``path`` (parent folders created); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path)
    return path


def plot_top_view(poses: np.ndarray, path, title: str = "", reference: np.ndarray | None = None,
                  reference_label: str = "", aligned: tuple[np.ndarray, str] | None = None) -> Path:
    """Bird's-eye view of camera positions: x (right) against z (forward), equal axes, in metres.

    The one top view of the package: ``infer`` draws an estimate alone or over the sequence's
    ground truth, ``eval odom`` draws GT, the estimate as given and the aligned estimate.

    Args:
        poses: ``(N, 4, 4)`` ``T_w_k``, drawn as given.
        path: PNG to write.
        reference: optional ``(M, 4, 4)`` trajectory drawn underneath as given (no alignment),
            e.g. KITTI ground truth in the same frame as ``poses``.
        aligned: optional ``(positions (N, 3), label)``: the estimate after an alignment, dashed.

    Returns:
        ``path``.
    """
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) == 0:
        raise ValueError(f"poses must be (N, 4, 4) with N >= 1, got {poses.shape}")
    figure = new_figure(7, 7)
    ax = figure.add_subplot(1, 1, 1)
    if reference is not None:
        reference = np.asarray(reference, dtype=np.float64)
        ax.plot(reference[:, 0, 3], reference[:, 2, 3], color="#d62728", lw=1.5, label=reference_label or "reference")
    x, z = poses[:, 0, 3], poses[:, 2, 3]
    length = float(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1).sum())
    ax.plot(x, z, color="#1f77b4", lw=1.2, label=f"estimate, as given ({length:.4g} m)")
    if aligned is not None:
        positions, label = aligned
        ax.plot(positions[:, 0], positions[:, 2], color="#2ca02c", lw=1.0, ls="--", label=label)
    ax.plot(x[0], z[0], "ks", ms=6, mfc="none", label="start")
    ax.plot(x[-1], z[-1], "k^", ms=6, label="end")
    ax.set_xlabel("x [m] (right)")
    ax.set_ylabel("z [m] (forward)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title or "Trajectory (top view)", fontsize=10)
    figure.tight_layout()
    return save_figure(figure, path)


def depth_colors(depth: np.ndarray, near: float = NEAR_M, far: float = FAR_M, cmap: str = "magma") -> np.ndarray:
    """Colour-map depth on a fixed log scale: ``near`` and closer brightest, ``far`` and beyond
    darkest; values <= 0 (no depth) black.

    Args:
        depth: ``(H, W)`` metres.

    Returns:
        ``(H, W, 3)`` uint8.
    """
    import matplotlib

    depth = np.asarray(depth, dtype=np.float64)
    if depth.ndim != 2:
        raise ValueError(f"depth must be (H, W), got {depth.shape}")
    if not 0 < near < far:
        raise ValueError(f"need 0 < near < far, got {near} and {far}")
    valid = depth > 0
    log_depth = np.log(np.where(valid, np.maximum(depth, 1e-9), far))
    norm = np.clip((np.log(far) - log_depth) / (np.log(far) - np.log(near)), 0.0, 1.0)
    rgb = matplotlib.colormaps[cmap](norm, bytes=True)[..., :3]
    rgb[~valid] = 0
    return np.ascontiguousarray(rgb)


def resize_rgb(image: np.ndarray, width: int, height: int) -> np.ndarray:
    """``(H, W, 3)`` uint8 resized to ``(height, width, 3)`` (bilinear; unchanged if the size matches)."""
    from PIL import Image

    if image.shape[:2] == (height, width):
        return image
    return np.asarray(Image.fromarray(image).resize((width, height), Image.BILINEAR))


def depth_strip(pred: np.ndarray, gt: np.ndarray | None = None, image: np.ndarray | None = None,
                near: float = NEAR_M, far: float = FAR_M) -> np.ndarray:
    """Image | predicted depth | GT depth stacked top to bottom, at the prediction's size.

    Args:
        pred: ``(H, W)`` metres. gt: ``(H', W')`` metres (0 = no value; resized nearest, so sparse
            LiDAR points stay points) or None. image: ``(H'', W'', 3)`` uint8 or None.

    Returns:
        ``(k H, W, 3)`` uint8, ``k`` = 1 to 3 panels; both depths on the same fixed scale.
    """
    from PIL import Image

    pred = np.asarray(pred)
    if pred.ndim != 2:
        raise ValueError(f"pred must be (H, W), got {pred.shape}")
    height, width = pred.shape
    panels = []
    if image is not None:
        panels.append(resize_rgb(np.asarray(image, dtype=np.uint8), width, height))
    panels.append(depth_colors(pred, near, far))
    if gt is not None:
        gt = np.asarray(gt, dtype=np.float32)
        if gt.shape != pred.shape:
            gt = np.asarray(Image.fromarray(gt).resize((width, height), Image.NEAREST))
        panels.append(depth_colors(gt, near, far))
    return np.concatenate(panels, axis=0)


def scale_bar_m(extent_m: float) -> float:
    """The longest 1, 2 or 5 x 10^k metres that fits a quarter of a view ``extent_m`` wide."""
    quarter = extent_m / 4
    power = 10.0 ** np.floor(np.log10(quarter))
    return float(max(m * power for m in (1, 2, 5) if m * power <= quarter * (1 + 1e-9)))


def _font(pixels: int):
    """Pillow's built-in font at ``pixels`` height (Pillow >= 10.1), else its fixed bitmap font."""
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=pixels)
    except TypeError:  # Pillow < 10.1: one size only
        return ImageFont.load_default()


@dataclass(frozen=True)
class TopViewFrame:
    """A square window of the ground plane: ``x`` in ``[x_min, x_min + extent]``, ``z`` likewise (metres)."""

    x_min: float
    z_min: float
    extent: float

    @staticmethod
    def around(points_xz: np.ndarray, margin: float = 0.08, min_extent_m: float = 10.0) -> "TopViewFrame":
        """The smallest square holding ``points_xz`` ``(K, 2)`` with a ``margin`` (fraction of the side)."""
        points_xz = np.asarray(points_xz, dtype=np.float64).reshape(-1, 2)
        low, high = points_xz.min(0), points_xz.max(0)
        side = max(float((high - low).max()), min_extent_m) * (1 + 2 * margin)
        centre = (low + high) / 2
        return TopViewFrame(float(centre[0] - side / 2), float(centre[1] - side / 2), side)

    def holds(self, points_xz: np.ndarray) -> bool:
        points_xz = np.asarray(points_xz, dtype=np.float64).reshape(-1, 2)
        low = np.array([self.x_min, self.z_min])
        return bool(np.all(points_xz >= low) and np.all(points_xz <= low + self.extent))

    def grown(self, points_xz: np.ndarray) -> "TopViewFrame":
        """This window if it holds ``points_xz``, else one around both (windows only grow, so a
        video's view zooms out as the trajectory leaves it, and never jitters)."""
        if self.holds(points_xz):
            return self
        corners = np.array([[self.x_min, self.z_min], [self.x_min + self.extent, self.z_min + self.extent]])
        return TopViewFrame.around(np.concatenate([corners, np.asarray(points_xz).reshape(-1, 2)]), margin=0.05)


def draw_top_view(
    points_xz: np.ndarray,
    size: int,
    window: TopViewFrame,
    reference_xz: np.ndarray | None = None,
    label: str = "",
) -> np.ndarray:
    """Raster bird's-eye view (x right, z up the picture) of a trajectory so far, for video frames.

    Args:
        points_xz: ``(K, 2)`` positions ``(x, z)`` in metres, K >= 1; the last is marked.
        size: side of the square picture in pixels.
        window: the ground-plane square shown.
        reference_xz: ``(M, 2)`` drawn underneath (e.g. ground truth), or None.
        label: a line of text at the top left.

    Returns:
        ``(size, size, 3)`` uint8: white, reference red, estimate blue, a 10^k m scale bar.
    """
    from PIL import Image, ImageDraw

    points_xz = np.asarray(points_xz, dtype=np.float64).reshape(-1, 2)
    if len(points_xz) == 0:
        raise ValueError("points_xz must hold at least one position")
    canvas = Image.new("RGB", (size, size), (255, 255, 255))
    draw = ImageDraw.Draw(canvas)
    scale = (size - 1) / window.extent

    def pixels(xz):
        u = (xz[:, 0] - window.x_min) * scale
        v = (size - 1) - (xz[:, 1] - window.z_min) * scale
        return [(float(a), float(b)) for a, b in zip(u, v)]

    width = max(2, size // 96)  # at least 2 px: a 1 px colour line fades in 4:2:0 video
    if reference_xz is not None and len(reference_xz) > 1:
        draw.line(pixels(np.asarray(reference_xz, dtype=np.float64)), fill=REFERENCE_RGB, width=width)
    if len(points_xz) > 1:
        draw.line(pixels(points_xz), fill=ESTIMATE_RGB, width=width)
    u, v = pixels(points_xz[-1:])[0]
    r = max(2, size // 64)
    draw.ellipse((u - r, v - r, u + r, v + r), fill=(0, 0, 0))
    bar_m = scale_bar_m(window.extent)
    bar_px = bar_m * scale
    font = _font(max(9, size // 24))
    y = size - 1 - max(3, size // 40)
    draw.line([(4, y), (4 + bar_px, y)], fill=(0, 0, 0), width=max(1, size // 200))
    draw.text((8 + bar_px, y), f"{bar_m:g} m", fill=(0, 0, 0), font=font, anchor="lm")
    if label:
        draw.text((3, 2), label, fill=(0, 0, 0), font=font)
    return np.asarray(canvas)
