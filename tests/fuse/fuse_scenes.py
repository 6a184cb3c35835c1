"""Analytic scenes for the fusion tests: depth maps of a sphere rendered by ray-sphere
intersection at every pixel centre, and of fronto-parallel planes, so that any fused point off
the surface is the fusion's fault."""
import numpy as np

from cider_pipeline.geometry import Camera, look_at

RADIUS = 1.0


def ring_cameras(n, W=64, H=48, dist=4.0):
    """n cameras on a (slightly wavy) ring of radius ``dist`` looking at the origin."""
    f = 1.2 * W
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])
    cams = []
    for i in range(n):
        a = 2 * np.pi * i / n
        C = [dist * np.cos(a), dist * np.sin(a), 0.3 * np.sin(3 * a)]
        R, t = look_at(C, [0, 0, 0])
        cams.append(Camera(K, R, t, W, H, name=f"v{i}"))
    return cams


def sphere_hits(cam, r=RADIUS):
    """(depth HxW float32, 0 off the sphere; world points HxWx3) of a sphere at the origin."""
    uv = cam.pixel_grid().reshape(-1, 2)
    # world directions whose camera-z component is 1: the ray parameter is the depth
    rays = np.concatenate([uv, np.ones((len(uv), 1))], 1) @ np.linalg.inv(cam.K).T @ cam.R
    C = cam.center
    a, b, c = np.sum(rays * rays, 1), rays @ C, C @ C - r * r
    disc = b * b - a * c
    d = np.where(disc > 0, (-b - np.sqrt(np.maximum(disc, 0))) / a, 0.0)
    X = C + rays * d[:, None]
    return d.reshape(cam.height, cam.width).astype(np.float32), X.reshape(cam.height, cam.width, 3)


def sphere_scene(n=8, W=64, H=48):
    cams = ring_cameras(n, W, H)
    depths = [sphere_hits(c)[0] for c in cams]
    confs = [(d > 0).astype(np.float32) for d in depths]
    sources = [[j for j in range(n) if j != i] for i in range(n)]
    return cams, depths, confs, sources


def uneven_sphere_scene():
    """The sphere scene made harder: a noisy view, an unconfident region, random colours and a
    view without, a mask, uneven source lists and a view without sources."""
    cams, depths, confs, sources = sphere_scene(n=8)
    rng = np.random.default_rng(3)
    depths[3] = depths[3] * (1 + 0.01 * rng.standard_normal(depths[3].shape)).astype(np.float32)
    confs[5] = np.where(rng.random(confs[5].shape) < 0.3, 0.5, confs[5]).astype(np.float32)
    colors = [rng.integers(0, 256, (48, 64, 3), dtype=np.uint8) for _ in cams]
    colors[2] = None
    masks = [None] * len(cams)
    masks[1] = np.ones((48, 64), bool)
    masks[1][:, :20] = False
    sources = [s[: 3 + i % 5] for i, s in enumerate(sources)]
    sources[6] = []
    return cams, depths, confs, colors, masks, sources


def plane_cameras(xs, W=40, H=30, f=50.0):
    """Cameras with R = I at (x, 0, 0) for x in xs: the image's top half sees world y < 0."""
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])
    return [Camera(K, np.eye(3), [-x, 0.0, 0.0], W, H) for x in xs]


def plane_depth(cam, z=5.0):
    return np.full((cam.height, cam.width), z, np.float32)


def radial_error(points):
    return np.abs(np.linalg.norm(points, axis=1) - RADIUS) / RADIUS


def boxes_depth(cam, boxes, ground=0.0):
    """Depth (HxW float32, 0 where a ray meets nothing) of the plane z = ``ground`` and the
    axis-aligned ``boxes`` (each ``(lo, hi)``) at every pixel centre: the nearest hit, exactly."""
    uv = cam.pixel_grid().reshape(-1, 2)
    rays = np.concatenate([uv, np.ones((len(uv), 1))], 1) @ np.linalg.inv(cam.K).T @ cam.R  # depth 1
    C = cam.center
    with np.errstate(divide="ignore", invalid="ignore"):
        t_best = np.where(rays[:, 2] < 0, (ground - C[2]) / rays[:, 2], np.inf)
        for lo, hi in boxes:
            t0 = (np.asarray(lo)[None] - C[None]) / rays
            t1 = (np.asarray(hi)[None] - C[None]) / rays
            near = np.nanmax(np.minimum(t0, t1), axis=1)
            far = np.nanmin(np.maximum(t0, t1), axis=1)
            hit = (near <= far) & (near > 0)
            t_best = np.where(hit & (near < t_best), near, t_best)
    d = np.where(np.isfinite(t_best) & (t_best > 0), t_best, 0.0)
    return d.reshape(cam.height, cam.width).astype(np.float32)


BOXES = [((-1.2, -0.9, 0.0), (-0.3, 0.1, 0.6)), ((0.2, 0.3, 0.0), (1.1, 1.0, 0.35)),
         ((-0.2, -1.3, 0.0), (0.6, -0.5, 0.9))]


def city_scene(n=24, W=48, H=36, k=6, noise=0.002, seed=0):
    """A ground plane with three boxes seen from ``n`` cameras above it (a wavy grid, tilted
    toward the centre), depth with relative noise ``noise``, random colours, random confidences,
    and as sources the ``k`` nearest cameras: (cameras, depths, confs, colors, sources)."""
    rng = np.random.default_rng(seed)
    f = 1.1 * W
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])
    side = int(np.ceil(np.sqrt(n)))
    cams = []
    for i in range(n):
        gx, gy = (i % side) / max(1, side - 1) - 0.5, (i // side) / max(1, side - 1) - 0.5
        C = np.array([3.0 * gx + 0.1 * np.sin(5 * i), 3.0 * gy, 2.6 + 0.3 * np.cos(3 * i)])
        target = np.array([0.6 * gx, 0.6 * gy, 0.0])
        R, t = look_at(C, target, up=[0.0, 1.0, 0.0])
        cams.append(Camera(K, R, t, W, H, name=f"v{i}"))
    depths, confs, colors = [], [], []
    for c in cams:
        d = boxes_depth(c, BOXES)
        d = (d * (1 + noise * rng.standard_normal(d.shape))).astype(np.float32)
        depths.append(d)
        confs.append(np.where(rng.random(d.shape) < 0.9, 1.0, 0.5).astype(np.float32))
        colors.append(rng.integers(0, 256, (H, W, 3), dtype=np.uint8))
    centres = np.array([c.center for c in cams])
    sources = [[int(j) for j in np.argsort(np.linalg.norm(centres - centres[i], axis=1), kind="stable")[1:k + 1]]
               for i in range(n)]
    return cams, depths, confs, colors, sources


def floater_scene(seen_by=(0, 1, 2), xs=(0.0, 0.2, 0.4, 0.6, 0.8), z_plane=5.0, z_square=4.0, half=0.5):
    """Cameras of :func:`plane_cameras` at ``xs`` over the plane z = ``z_plane``, and a square
    (|x|, |y| <= ``half``) at z = ``z_square`` in the depth maps of the views ``seen_by`` only: the
    other views see the plane through it.  Returns cameras and depth maps."""
    cams = plane_cameras(list(xs))
    depths = []
    for i, cam in enumerate(cams):
        d = plane_depth(cam, z_plane)
        if i in seen_by:
            uv = cam.pixel_grid()
            x = cam.center[0] + z_square * (uv[..., 0] - cam.K[0, 2]) / cam.K[0, 0]
            y = cam.center[1] + z_square * (uv[..., 1] - cam.K[1, 2]) / cam.K[1, 1]
            d[(np.abs(x) <= half) & (np.abs(y) <= half)] = z_square
        depths.append(d)
    return cams, depths
