"""pickscan_tasks.synth.render: the fast paths (analytic room, silhouette-limited casts, object-frame
casts of the held object) give the hits of one brute-force BVH of everything, cast over every ray."""

from __future__ import annotations

import numpy as np
import open3d as o3d

from pickscan_tasks.synth.arm import plan_script
from pickscan_tasks.synth.generate import rgb_intrinsics
from pickscan_tasks.synth.render import ARM_ID, Renderer
from pickscan_tasks.synth.scene import build_room, load_objects, place_objects
from storage.geometry import scale_intrinsics


def _brute_force(renderer, room, objs, cam, poses, arm):
    """(t, instance) of every ray against a single BVH of the room, every object and the arm."""
    scene = o3d.t.geometry.RaycastingScene()
    inst_of = []
    for s in room:
        scene.add_triangles(o3d.core.Tensor(s.vertices.astype(np.float32)), o3d.core.Tensor(s.faces.astype(np.uint32)))
        inst_of.append(0)
    for k, o in enumerate(objs):
        v = o.mesh.vertices @ poses[k][:3, :3].T + poses[k][:3, 3]
        scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(o.mesh.faces.astype(np.uint32)))
        inst_of.append(k + 1)
    if arm is not None:
        av, af, _ = arm.mesh()
        scene.add_triangles(o3d.core.Tensor(av.astype(np.float32)), o3d.core.Tensor(af.astype(np.uint32)))
        inst_of.append(ARM_ID)
    R = cam[:3, :3]
    d = np.stack([renderer.dx, renderer.dy, np.ones_like(renderer.dx)], axis=1) @ R.T
    rays = np.concatenate([np.broadcast_to(cam[:3, 3], d.shape), d], axis=1).astype(np.float32)
    hit = scene.cast_rays(o3d.core.Tensor(rays))
    t = hit["t_hit"].numpy()
    g = hit["geometry_ids"].numpy()
    inst = np.where(np.isfinite(t), np.asarray(inst_of + [0], np.uint8)[np.minimum(g, len(inst_of))], 0)
    return t.reshape(renderer.Hr, renderer.Wr), inst.reshape(renderer.Hr, renderer.Wr)


def test_fast_paths_match_a_brute_force_cast(tiny_cfg):
    cfg = tiny_cfg
    seeds = np.random.SeedSequence(cfg.seed).spawn(6)
    objs = load_objects(cfg)
    place_objects(cfg, objs, np.random.default_rng(seeds[0]))
    room = build_room(cfg, np.random.default_rng(seeds[1]))
    script = plan_script(cfg, objs, np.random.default_rng(seeds[2]))
    W, H = cfg.rgb_size
    dw, dh = cfg.depth_size
    renderer = Renderer(cfg, scale_intrinsics(rgb_intrinsics(cfg.rgb_size), dw / W, dh / H), room, objs)
    assert len(renderer.analytic) == len(room) and not renderer.meshed_surfaces
    times = np.linspace(0, script.duration - 0.1, 40)
    cams = script.camera(times)
    kinds = set()
    for t, cam in zip(times, cams):
        poses = np.stack([script.object_poses(k, np.array([t]))[0] for k in range(len(objs))])
        held = script.held(t)
        arm = script.arm(t, cam)
        frame = renderer.render(cam, poses, None if held is None else held.k, arm)
        t_ref, inst_ref = _brute_force(renderer, room, objs, cam, poses, arm)
        mismatch = frame.instance != inst_ref
        assert mismatch.sum() <= 2, (t, int(mismatch.sum()))  # (a tie at an exact contact could differ)
        both = np.isfinite(t_ref) & ~mismatch
        np.testing.assert_allclose(frame.t[both], t_ref[both], rtol=2e-5, atol=2e-6)
        assert (np.isfinite(frame.t) == np.isfinite(t_ref)).all()
        kinds.add((held is not None, arm is not None))
    assert kinds == {(False, False), (False, True), (True, True)}
