"""Tests of the synthetic bin generator: geometry, physics, ground truth, noise, synth."""
import json

import cv2
from grasp_perception.camera import CameraIntrinsics, depth_from_millimetres, RigidTransform
from grasp_perception.config import PipelineConfig
from grasp_perception.sim import noise as sensor
from grasp_perception.sim.render import box_mesh, make_raycasting_scene, render, Surface
from grasp_perception.sim.scene import d435_intrinsics, default_camera, \
    DEFAULT_CAMERA_HEIGHT, generate_scene
from grasp_perception.sim.shapes import make_shape, random_dims, rot_axis, rot_z, SHAPES
import numpy as np
import pytest

INTR = d435_intrinsics()


@pytest.fixture(scope='module')
def medium_scenes():
    return [generate_scene(rng=seed, difficulty='medium', n_objects=22) for seed in (1, 2, 3)]


@pytest.fixture(scope='module')
def easy_scene():
    return generate_scene(rng=11, difficulty='easy', n_objects=8)


def floor_surface(albedo=(0.3, 0.3, 0.3)):
    v, t = box_mesh((-1.0, -1.0, -0.02), (1.0, 1.0, 0.0))
    return Surface(vertices=v, triangles=t, instance_id=0, albedo=np.asarray(albedo))


def sample_inside(shape, n, rng):
    lo, hi = shape.vertices.min(axis=0), shape.vertices.max(axis=0)
    pts = rng.uniform(lo, hi, (n * 8, 3))
    pts = pts[shape.contains(pts)]
    return pts[:n]


def sample_surface(vertices, triangles, n, rng):
    a, b, c = (vertices[triangles[:, i]] for i in range(3))
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    tri = rng.choice(len(triangles), n, p=area / area.sum())
    r1, r2 = rng.random((2, n))
    s = np.sqrt(r1)
    return ((1 - s)[:, None] * a[tri] + (s * (1 - r2))[:, None] * b[tri]
            + (s * r2)[:, None] * c[tri])


# -- rendering ------------------------------------------------------------------------------

@pytest.mark.parametrize('tilt_deg', [0.0, 25.0])
def test_rendered_floor_depth_matches_the_plane(tilt_deg):
    height = 0.7
    cam = default_camera(height)
    tilt = rot_axis(np.array([1.0, 0.3, 0.0]), np.radians(tilt_deg))
    cam = RigidTransform(tilt @ cam.rotation, cam.translation)
    out = render([floor_surface()], INTR, cam, light_xyz=np.array([0.0, 0.0, 2.0]),
                 rng=np.random.default_rng(0))
    v, u = np.mgrid[0:INTR.height, 0:INTR.width]
    d_cam = np.stack([(u - INTR.cx) / INTR.fx, (v - INTR.cy) / INTR.fy, np.ones(u.shape)], -1)
    d_base = d_cam @ cam.rotation.T
    expected = height / -d_base[..., 2]  # unit camera-z rays: hit distance = depth
    np.testing.assert_allclose(out.depth, expected, rtol=1e-5, atol=1e-6)
    if tilt_deg == 0.0:
        assert np.allclose(out.depth, height, atol=1e-6)
    # The floor's normal is base +Z, seen from the camera.
    np.testing.assert_allclose(out.normals.reshape(-1, 3),
                               np.broadcast_to(cam.rotation.T @ [0, 0, 1], (u.size, 3)),
                               atol=1e-5)
    assert np.all(out.instance_ids == 0)


def test_crank_shows_two_holes_of_different_size():
    rng = np.random.default_rng(4)
    dims = random_dims('crank', rng)
    shape = make_shape('crank', dims)
    assert shape.n_holes == 2
    assert dims['hole_radius_big'] > 1.3 * dims['hole_radius_small']
    pose = RigidTransform(rot_z(0.6), np.array([0.01, -0.02, dims['thickness'] / 2]))
    part = Surface(vertices=pose.apply(shape.vertices), triangles=shape.triangles,
                   instance_id=1, albedo=np.full(3, 0.5), shape=shape, pose=pose)
    cam = default_camera(0.6)
    out = render([floor_surface(), part], INTR, cam, light_xyz=np.array([0.2, 0.1, 1.5]),
                 rng=rng)
    mask = (out.instance_ids == 1).astype(np.uint8)
    contours, hierarchy = cv2.findContours(mask, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    holes = [c for c, h in zip(contours, hierarchy[0]) if h[3] >= 0]
    assert len(holes) == 2
    areas = sorted(cv2.contourArea(c) for c in holes)
    ratio = (dims['hole_radius_big'] / dims['hole_radius_small']) ** 2
    assert areas[1] / areas[0] == pytest.approx(ratio, rel=0.25)
    # The holes lie where the local hole centres project.
    for x, r in ((-dims['hole_distance'] / 2, dims['hole_radius_big']),
                 (dims['hole_distance'] / 2, dims['hole_radius_small'])):
        centre = pose.apply(np.array([x, 0.0, dims['thickness'] / 2]))
        u, v = INTR.project(cam.inverse().apply(centre))
        assert mask[int(round(v)), int(round(u))] == 0
        ring_px = INTR.project(cam.inverse().apply(centre + [1.4 * r, 0, 0]))
        assert mask[int(round(ring_px[1])), int(round(ring_px[0]))] == 1


@pytest.mark.parametrize('name', SHAPES)
def test_shapes_are_closed_consistent_solids(name):
    rng = np.random.default_rng(7)
    shape = make_shape(name, random_dims(name, rng))
    v, t = shape.vertices, shape.triangles
    a, b, c = v[t[:, 0]], v[t[:, 1]], v[t[:, 2]]
    volume = np.einsum('ij,ij->i', a, np.cross(b, c)).sum() / 6.0
    inside = sample_inside(shape, 4000, rng)
    box_volume = np.prod(v.max(axis=0) - v.min(axis=0))
    # Outward winding gives a positive volume equal to the inside test's volume.
    pts = rng.uniform(v.min(axis=0), v.max(axis=0), (40000, 3))
    mc_volume = shape.contains(pts).mean() * box_volume
    assert volume > 0
    assert volume == pytest.approx(mc_volume, rel=0.05)
    scene, _ = make_raycasting_scene([(v, t)])
    import open3d as o3d
    occ = scene.compute_occupancy(o3d.core.Tensor(inside[:500].astype(np.float32))).numpy()
    assert occ.mean() > 0.98
    if name == 'ring':  # the centroid lies in the hole
        assert not shape.contains(shape.volume_centroid()[None])[0]


# -- physics of the pile ------------------------------------------------------------------------

def test_objects_do_not_interpenetrate(medium_scenes):
    rng = np.random.default_rng(0)
    for scene in medium_scenes:
        inside = {o.id: o.pose.apply(sample_inside(o.make_shape(), 600, rng))
                  for o in scene.objects}
        to_bin = scene.bin.bin_to_base.inverse()
        lx, ly, _ = scene.bin.inner_size
        for obj in scene.objects:
            local = to_bin.apply(inside[obj.id])
            assert local[:, 2].min() > -1e-3, f'object {obj.id} is below the floor'
            assert np.all(np.abs(local[:, 0]) < lx / 2 + 1e-3)
            assert np.all(np.abs(local[:, 1]) < ly / 2 + 1e-3)
            for other in scene.objects:
                reach = obj.make_shape().bounding_radius + other.make_shape().bounding_radius
                near = np.linalg.norm(obj.pose.translation - other.pose.translation) < reach
                if other.id != obj.id and near:
                    hits = other.contains(inside[obj.id], margin=1e-3)
                    assert not hits.any(), (
                        f'seed {scene.seed}: object {obj.id} ({obj.shape}) is inside '
                        f'{other.id} ({other.shape}) at {hits.sum()} points')


def test_objects_rest_on_the_floor_or_on_others(medium_scenes):
    import open3d as o3d
    rng = np.random.default_rng(1)
    for scene in medium_scenes:
        to_bin = scene.bin.bin_to_base.inverse()
        meshes = {o.id: o.mesh() for o in scene.objects}
        on_others = 0
        for obj in scene.objects:
            v, t = meshes[obj.id]
            lowest = to_bin.apply(v)[:, 2].min()
            assert lowest > -1e-3, f'seed {scene.seed}: object {obj.id} is below the floor'
            assert obj.supports, obj
            if obj.supports == [0]:
                assert lowest < 1.5e-3, f'seed {scene.seed}: object {obj.id} hovers'
                continue
            others = [meshes[i] for i in obj.supports if i != 0]
            rc, _ = make_raycasting_scene(others)
            pts = np.concatenate([v, sample_surface(v, t, 4000, rng)]).astype(np.float32)
            gap = rc.compute_distance(o3d.core.Tensor(pts)).numpy().min()
            gap = min(gap, lowest) if 0 in obj.supports else gap
            # First contact is exact on the drop heightmap (2 mm cells, dilated support).
            assert gap < 3.5e-3, f'seed {scene.seed}: object {obj.id} floats {gap * 1e3:.1f} mm'
            on_others += 1
        assert on_others > 0  # dense piles stack


def test_scene_sizes_and_shapes_per_difficulty(easy_scene, medium_scenes):
    assert {o.shape for o in easy_scene.objects} <= {'box', 'cylinder'}
    assert 6 <= len(easy_scene.objects) <= 8
    for o in easy_scene.objects:
        size = np.ptp(o.make_shape().vertices, axis=0)
        assert 0.029 <= size.max() <= 0.151
    shapes = {o.shape for s in medium_scenes for o in s.objects}
    assert len(shapes) >= 6
    for scene in medium_scenes:
        assert 15 <= len(scene.objects) <= 22
        assert [o.id for o in scene.objects] == list(range(1, len(scene.objects) + 1))


# -- ground truth ---------------------------------------------------------------------------------

def test_ground_truth_is_consistent(medium_scenes, easy_scene):
    for scene in [easy_scene, *medium_scenes]:
        h, w = scene.intrinsics.shape
        assert scene.rgb.shape == (h, w, 3) and scene.rgb.dtype == np.uint8
        assert scene.depth.dtype == np.float32 and scene.depth_clean.dtype == np.float32
        assert scene.instance_ids.dtype == np.int32
        counts = np.bincount(scene.instance_ids.ravel(), minlength=len(scene.objects) + 1)
        for obj in scene.objects:
            assert counts[obj.id] == obj.pixel_count
            assert 0.0 <= obj.visible_fraction <= 1.0
            if obj.pixel_count and not obj.occluded:
                assert obj.visible_fraction > 0.97, obj
            if obj.visible_fraction < 0.9 and obj.pixel_count:
                assert obj.occluded, obj
            assert set(obj.occluders) <= {o.id for o in scene.objects} - {obj.id}
        assert any(o.occluded for o in scene.objects) or len(scene.objects) < 5
        n = scene.normals
        has = np.isfinite(n).all(axis=2)
        np.testing.assert_array_equal(has, np.isfinite(scene.depth_clean))
        np.testing.assert_allclose(np.linalg.norm(n[has], axis=1), 1.0, atol=1e-4)
        v, u = np.nonzero(has)
        rays = np.stack([(u - scene.intrinsics.cx) / scene.intrinsics.fx,
                         (v - scene.intrinsics.cy) / scene.intrinsics.fy, np.ones(len(u))], 1)
        assert np.all(np.sum(n[v, u] * rays, axis=1) < 1e-6)  # facing the camera
        # top_z is the highest visible point, from the clean depth.
        pts = scene.camera_to_base.apply(scene.intrinsics.backproject(
            u, v, scene.depth_clean[v, u]))
        ids = scene.instance_ids[v, u]
        for obj in scene.objects:
            if obj.pixel_count:
                assert pts[ids == obj.id, 2].max() == pytest.approx(obj.top_z, abs=1e-4)
        doc = json.loads(json.dumps(scene.ground_truth()))
        assert len(doc['objects']) == len(scene.objects)
        assert set(doc) >= {'intrinsics', 'camera_to_base', 'objects', 'bin'}
        PipelineConfig().replace(scene.config_overrides())


def test_floor_normals_and_flat_box_tops_match_poses(easy_scene):
    s = easy_scene
    up_cam = s.camera_to_base.inverse().apply_vector(np.array([0.0, 0.0, 1.0]))
    v, u = np.nonzero((s.instance_ids == 0) & np.isfinite(s.depth_clean))
    pts = s.camera_to_base.apply(s.intrinsics.backproject(u, v, s.depth_clean[v, u]))
    local = s.bin.bin_to_base.inverse().apply(pts)
    inner = np.asarray(s.bin.inner_size[:2]) / 2 - 0.005  # away from the wall bottoms
    on_floor = (np.abs(local[:, 2]) < 1e-4) & np.all(np.abs(local[:, :2]) < inner, axis=1)
    assert on_floor.sum() > 1000
    nf = s.normals[v, u][on_floor]
    np.testing.assert_allclose(nf, np.broadcast_to(up_cam, nf.shape), atol=1e-4)


def test_default_cell_matches_the_config_defaults():
    scene = generate_scene(rng=5, difficulty='easy', n_objects=3, camera_jitter=False,
                           camera_height=DEFAULT_CAMERA_HEIGHT)
    defaults = PipelineConfig()
    config = defaults.replace(scene.config_overrides())
    assert config == defaults
    assert scene.intrinsics.fx == 615.0 and scene.intrinsics.width == 640


def test_generation_is_deterministic_by_seed():
    a = generate_scene(rng=21, difficulty='medium', n_objects=10)
    b = generate_scene(rng=21, difficulty='medium', n_objects=10)
    c = generate_scene(rng=22, difficulty='medium', n_objects=10)
    np.testing.assert_array_equal(a.rgb, b.rgb)
    np.testing.assert_array_equal(a.depth, b.depth)
    np.testing.assert_array_equal(a.instance_ids, b.instance_ids)
    assert a.ground_truth() == b.ground_truth()
    assert not np.array_equal(a.instance_ids, c.instance_ids)


def test_bad_arguments_raise_value_errors():
    with pytest.raises(ValueError, match='hard'):
        generate_scene(difficulty='hard')
    with pytest.raises(ValueError, match='n_objects'):
        generate_scene(n_objects=0)
    with pytest.raises(ValueError, match='camera_height'):
        generate_scene(camera_height=5.0)
    with pytest.raises(ValueError, match='shape'):
        make_shape('torus', {})


# -- sensor noise --------------------------------------------------------------------------------

def plane(depth_m, shape=(240, 320)):
    return np.full(shape, depth_m, np.float32)


def test_depth_noise_grows_quadratically_and_is_quantised():
    intr = CameraIntrinsics(fx=307.5, fy=307.5, cx=159.5, cy=119.5, width=320, height=240)
    normals = np.zeros((240, 320, 3), np.float32)
    normals[..., 2] = -1.0
    stds = {}
    for z in (0.6, 1.0):
        noisy = sensor.add_depth_noise(plane(z), normals, intr, rng=3, holes=0.0,
                                       sigma_at_06=0.0015)
        assert np.isfinite(noisy).all()
        np.testing.assert_allclose(noisy * 1000, np.round(noisy * 1000), atol=1e-3)
        stds[z] = float(np.std(noisy - z))
    assert stds[0.6] == pytest.approx(0.0015, rel=0.3)
    assert stds[1.0] / stds[0.6] == pytest.approx((1.0 / 0.6) ** 2, rel=0.2)
    holey = sensor.add_depth_noise(plane(0.8), normals, intr, rng=3)
    assert 0.0005 < np.isnan(holey).mean() < 0.05


def test_stereo_shadow_is_left_of_foreground_edges():
    intr = CameraIntrinsics(fx=615.0, fy=615.0, cx=159.5, cy=119.5, width=320, height=240)
    depth = plane(0.8)
    depth[80:160, 120:200] = 0.6  # a box 20 cm above the floor
    hidden = sensor.stereo_shadow(depth, intr, baseline_m=0.05)
    width = 615.0 * 0.05 * (1 / 0.6 - 1 / 0.8)
    band = np.nonzero(hidden[120])[0]
    assert band.min() == pytest.approx(120 - width, abs=1.5) and band.max() == 119
    assert not hidden[:, 200:].any() and not hidden[:, 120:200].any()


def test_scene_noise_switch(easy_scene):
    assert np.isnan(easy_scene.depth).mean() > np.isnan(easy_scene.depth_clean).mean()
    err = np.abs(easy_scene.depth - easy_scene.depth_clean)
    assert 0.0003 < np.nanmedian(err) < 0.003
    clean = generate_scene(rng=11, difficulty='easy', n_objects=8, noise=False)
    np.testing.assert_array_equal(clean.instance_ids, easy_scene.instance_ids)
    np.testing.assert_allclose(clean.depth, easy_scene.depth_clean, atol=0.0005 + 1e-6)


# -- synth ---------------------------------------------------------------------------------

def test_synthesize_writes_images_coco_bag_and_params(tmp_path):
    from pycocotools import mask as mask_utils

    from grasp_perception.bag import read_rgbd_frames
    from grasp_perception.sim.synth import synthesize
    summary = synthesize(tmp_path / 'out', scenes=2, seed=4, difficulty='mixed', rate=4.0)
    out = tmp_path / 'out'
    assert summary['scenes'] == 2
    coco = json.loads((out / 'annotations.json').read_text())
    assert [c['name'] for c in coco['categories']] == ['object']
    assert len(coco['images']) == 2 and coco['annotations']
    for image in coco['images']:
        rgb = cv2.imread(str(out / image['file_name']))
        assert rgb.shape == (480, 640, 3)
        depth_mm = cv2.imread(str(out / image['depth_file']), cv2.IMREAD_UNCHANGED)
        assert depth_mm.dtype == np.uint16
        gt = json.loads((out / image['scene_gt']).read_text())
        stem = image['file_name'].split('/')[-1][:6]
        ids = cv2.imread(str(out / f'gt/{stem}_instances.png'), cv2.IMREAD_UNCHANGED)
        for ann in (a for a in coco['annotations'] if a['image_id'] == image['id']):
            mask = mask_utils.decode(ann['segmentation']).astype(bool)
            np.testing.assert_array_equal(mask, ids == ann['object_id'])
            assert gt['objects'][ann['object_id'] - 1]['pixel_count'] == ann['area']
        normals = np.load(out / f'gt/{stem}_normals.npy')
        assert normals.shape == (480, 640, 3)
        assert np.isfinite(depth_from_millimetres(depth_mm)).mean() > 0.8
    frames = list(read_rgbd_frames(summary['bag']))
    assert [f.stamp_ns - frames[0].stamp_ns for f in frames] == [0, 250_000_000]
    assert frames[1].ground_truth['difficulty'] == 'medium'
    assert frames[0].gt_instances.max() == len(frames[0].ground_truth['objects'])
    config = PipelineConfig.from_yaml(summary['params'])
    assert config.frames.camera_to_base_xyz == (0.0, 0.0, 0.8)
    for f in frames:
        assert f.ground_truth['camera_to_base']['xyz'] == [0.0, 0.0, 0.8]


def test_synth_refuses_a_non_empty_folder_unless_told_to_overwrite(tmp_path):
    import subprocess
    import sys

    from grasp_perception.sim.synth import synthesize
    out = tmp_path / 'out'
    synthesize(out, scenes=2, seed=1, bag=True, rate=4.0)
    (out / 'notes.txt').write_text('mine')
    run = subprocess.run([sys.executable, '-m', 'grasp_perception.cli', 'synth', '--scenes',
                          '1', '--out', str(out)], capture_output=True, text=True, timeout=120)
    assert run.returncode == 1 and 'exists and is not empty (use --overwrite' in run.stderr
    assert 'Traceback' not in run.stderr and len(list((out / 'images').iterdir())) > 0
    summary = synthesize(out, scenes=1, seed=2, bag=True, rate=4.0, overwrite=True)
    coco = json.loads((out / 'annotations.json').read_text())
    # Only the new scene: no stale images, annotations or bag messages of the old run.
    assert summary['scenes'] == 1 and len(coco['images']) == 1
    names = {p.name for p in (out / 'images').iterdir()}
    assert names == {coco['images'][0]['file_name'].split('/')[-1],
                     coco['images'][0]['depth_file'].split('/')[-1]}
    from grasp_perception.bag import read_rgbd_frames
    assert len(list(read_rgbd_frames(summary['bag']))) == 1
    assert (out / 'notes.txt').read_text() == 'mine'
