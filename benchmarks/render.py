"""Milliseconds per 640x480 frame of ``sim --render human`` (sim_bridge.render_human); prints JSON.

Run it on one core: ``taskset -c 0 .venv/bin/python benchmarks/render.py`` (BLAS is held to one
thread here too). The frames: the procedural walk seen from a camera orbiting it (one turn over
the frames) at 3-8 m and 1-4 m above the pelvis, f = 500 px, aimed at the pelvis. Reported,
each as the median and the 90th percentile over the frames, wall and process CPU time:

* ``human``: the whole frame (pose + skinning + joints read back, sky, grid, shadow, mesh);
* ``human_stages``: the pose alone, the background (sky, grid, shadow) alone, the mesh alone;
* ``human_full_mesh``: the same frame from the asset's full mesh (no vertex clustering);
* ``capsule``: the capsule figure (``sim --render``'s default) for comparison;
* ``among_obstacles``: ``human`` and ``capsule`` among the procedural ``park`` and ``street``
  (:func:`core.scene.procedural_scene` laid along the walk), the obstacles ray-cast and depth-tested
  against the subject (:mod:`sim_bridge.render_obstacles`), with the median share of the image they cover;
* ``moderngl_egl`` (only where ``moderngl`` imports and an EGL context opens): the full mesh
  through OpenGL on EGL (Mesa's llvmpipe software rasteriser, ``LP_NUM_THREADS`` as set; the
  command sets 1 unless given), vertices uploaded and pixels read back each frame.

``triangles_drawn`` is the median number of front-facing triangles painted. ``loadavg`` before
and after says how shared the machine was.
Usage: ``python benchmarks/render.py [--frames 60] [--warmup 5] [--seed 0]``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

WIDTH_PX, HEIGHT_PX, FOCAL_PX = 640, 480, 500.0


def cameras(joints_m: np.ndarray, frames: int):
    """One camera per frame: an orbit around the pelvis at varying range and height."""
    from core.camera import camera_looking_at

    out = []
    for k in range(frames):
        a = 2.0 * np.pi * k / frames
        r = 5.5 + 2.5 * np.sin(3.0 * a)
        h = 2.5 + 1.5 * np.cos(2.0 * a)
        p = joints_m[k % len(joints_m), 14]
        out.append(camera_looking_at(p + np.array([r * np.cos(a), r * np.sin(a), -h]), p))
    return out


def timed(fn, items, warmup: int) -> tuple[dict, list]:
    for item in items[:warmup]:
        fn(*item)
    wall, cpu, results = [], [], []
    for item in items:
        t0, c0 = time.perf_counter(), time.process_time()
        results.append(fn(*item))
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return {"wall_ms": _stats(wall), "cpu_ms": _stats(cpu)}, results


def _stats(seconds: list[float]) -> dict:
    ms = np.array(seconds) * 1e3
    return {"median": round(float(np.median(ms)), 2), "p90": round(float(np.percentile(ms, 90)), 2)}


def moderngl_timing(scene, items, warmup: int) -> dict | None:
    """The full mesh through moderngl on EGL, or None where moderngl or EGL is missing."""
    try:
        import moderngl
    except ImportError:
        return None
    try:
        ctx = moderngl.create_standalone_context(backend="egl")
    except Exception as exc:  # noqa: BLE001 - any failure to open a context means: not available here
        return {"error": f"{type(exc).__name__}: {exc}"}
    from sim_bridge.body import load_body_asset

    asset = load_body_asset()
    faces = asset.faces.astype(np.uint32)
    prog = ctx.program(
        vertex_shader="""#version 330
        uniform mat4 proj; in vec3 pos; in vec3 col; out vec3 c;
        void main() { gl_Position = proj * vec4(pos, 1.0); c = col; }""",
        fragment_shader="""#version 330
        in vec3 c; out vec4 f; void main() { f = vec4(c, 1.0); }""")
    vbo = ctx.buffer(reserve=asset.num_vertices * 12)
    colours = ctx.buffer(np.full((asset.num_vertices, 3), 0.6, dtype=np.float32).tobytes())
    ibo = ctx.buffer(faces.tobytes())
    vao = ctx.vertex_array(prog, [(vbo, "3f", "pos"), (colours, "3f", "col")], ibo)
    fbo = ctx.simple_framebuffer((WIDTH_PX, HEIGHT_PX))
    fbo.use()
    ctx.enable(moderngl.DEPTH_TEST | moderngl.CULL_FACE)

    def draw(joints_m, camera):
        from core.camera import world_to_camera

        posed = scene.body.pose(joints_m)
        pc = world_to_camera(posed.vertices_m, camera).astype(np.float32)
        near, far = 0.05, 100.0
        fx = 2.0 * FOCAL_PX / WIDTH_PX
        fy = 2.0 * FOCAL_PX / HEIGHT_PX
        proj = np.array([[fx, 0, 0, 0], [0, -fy, 0, 0], [0, 0, (far + near) / (far - near), -2 * far * near / (far - near)],
                         [0, 0, 1, 0]], dtype=np.float32)
        prog["proj"].write(proj.T.tobytes())
        vbo.write(pc.tobytes())
        fbo.clear(0.8, 0.9, 1.0, 1.0, depth=1.0)
        vao.render(moderngl.TRIANGLES)
        return np.frombuffer(fbo.read(components=3), dtype=np.uint8)

    timing, _ = timed(draw, items, warmup)
    timing["renderer"] = ctx.info.get("GL_RENDERER", "?")
    timing["lp_num_threads"] = os.environ.get("LP_NUM_THREADS")
    ctx.release()
    return timing


def among_obstacles(scene, items, intrinsics, warmup: int, seed: int) -> dict:
    """The human and capsule frames among the park's trees and the street's buildings and posts."""
    from core.scene import procedural_scene
    from sim_bridge.render import render_frame
    from sim_bridge.render_obstacles import obstacle_layer

    out = {}
    for name in ("park", "street"):
        place = procedural_scene(name, seed, start_ne_m=(0.0, 0.0), heading_rad=0.0, home_ne_m=(-50.0, 0.0))
        cover = [float(np.isfinite(obstacle_layer(place, c, intrinsics)[1]).mean()) for _, c in items]
        out[name] = {
            "obstacles": place.num_obstacles,
            "image_covered_median": round(float(np.median(cover)), 3),
            "human": timed(lambda j, c: scene.render(j, c, intrinsics, place), items, warmup)[0],
            "capsule": timed(lambda j, c: render_frame(j, c, intrinsics, obstacles=place), items, warmup)[0],
        }
    return out


def run(frames: int = 60, warmup: int = 5, seed: int = 0) -> dict:
    from threadpoolctl import threadpool_limits

    from core.camera import Intrinsics
    from sim_bridge.motion import load_motion
    from sim_bridge.render import background, draw_grid, render_frame
    from sim_bridge.render_human import HumanScene, draw_mesh, draw_shadow

    load_before = os.getloadavg()
    intrinsics = Intrinsics(WIDTH_PX, HEIGHT_PX, FOCAL_PX)
    clip = load_motion("walk", rate_hz=10.0, position_m=(0.0, 0.0), heading_rad=0.0, seed=seed)
    joints = clip.joints_m
    cams = cameras(joints, frames)
    items = [(joints[k % len(joints)], cams[k]) for k in range(frames)]
    out: dict = {"frames": frames, "image_px": [WIDTH_PX, HEIGHT_PX], "focal_px": FOCAL_PX, "motion": "walk"}
    with threadpool_limits(1):
        scene = HumanScene(joints, seed)
        out["subject"] = {"shape": scene.appearance.shape, "render_vertices": int(len(scene.mesh.vertex_index)),
                          "render_triangles": int(len(scene.mesh.faces))}
        out["human"], _ = timed(scene.render, [(j, c, intrinsics) for j, c in items], warmup)
        posed = [scene.body.pose(j, scene.mesh.vertex_index) for j, _ in items]
        out["human_stages"] = {
            "pose": timed(lambda j: scene.body.pose(j, scene.mesh.vertex_index), [(j,) for j, _ in items], warmup)[0],
        }

        def scenery(p, c):
            img = background(c, intrinsics)
            draw_grid(img, c, intrinsics, p.joints_m[14, :2])
            draw_shadow(img, p.vertices_m, c, intrinsics)
            return img

        out["human_stages"]["background"] = timed(scenery, [(p, c) for p, c in zip(posed, cams)], warmup)[0]
        canvas = background(cams[0], intrinsics)
        mesh_timing, drawn = timed(lambda p, c: draw_mesh(canvas, p.vertices_m, scene.mesh.faces, scene.face_bgr, c, intrinsics),
                                   [(p, c) for p, c in zip(posed, cams)], warmup)
        out["human_stages"]["mesh"] = mesh_timing
        out["triangles_drawn"] = int(np.median(drawn))
        full = HumanScene(joints, seed, lod_cell_m=0.0)
        out["human_full_mesh"], _ = timed(full.render, [(j, c, intrinsics) for j, c in items], warmup)
        out["capsule"], _ = timed(render_frame, [(j, c, intrinsics) for j, c in items], warmup)
        out["among_obstacles"] = among_obstacles(scene, items, intrinsics, warmup, seed)
        gl = moderngl_timing(full, items, warmup)
        if gl is not None:
            out["moderngl_egl"] = gl
    out["loadavg"] = {"before": [round(x, 2) for x in load_before], "after": [round(x, 2) for x in os.getloadavg()]}
    return out


def main() -> int:
    os.environ.setdefault("LP_NUM_THREADS", "1")  # before moderngl opens llvmpipe: one core
    parser = argparse.ArgumentParser(description="ms per 640x480 frame of the human renderer")
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if args.frames < 1 or args.warmup < 0:
        parser.error("--frames must be >= 1 and --warmup >= 0")
    print(json.dumps(run(args.frames, args.warmup, args.seed), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
