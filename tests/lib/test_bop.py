"""BOP: reader, results CSV, the pose-error metrics on cases with known answers, AR matching, and
`kneenav bop` / `bop-eval` end to end on a small constructed BOP dataset (and on the real LM-O
sample when ../shared/data is present)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from kneenav_pipeline.lib.bop import metrics as M
from kneenav_pipeline.lib.bop.dataset import BopDataset, pose_matrix, symmetry_transforms
from kneenav_pipeline.lib.bop.results import (Estimate, parse_result_name, read_results_csv, result_file_name,
                                              write_results_csv)
from kneenav_pipeline.lib.camera import Intrinsics
from kneenav_pipeline.lib.camera import make_T as _T
from kneenav_pipeline.lib.camera import rotation_about as _rot
from kneenav_pipeline.lib.errors import InputError

LMO = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "bop" / "lmo_sample" / "lmo"
INTR = Intrinsics(320, 240, 300.0, 300.0, 160.0, 120.0)


BOX_SYMMETRY = _T(_rot([0, 0, 1], 180))        # a box 80x50x30 mm is symmetric under 180 deg about z
BOX = np.array([[x, y, z] for x in (-40, 40) for y in (-25, 25) for z in (-15, 15)], float)


def test_identity_pose_has_zero_errors():
    T = _T(_rot([1, 2, 3], 40), (10, -20, 600))
    assert M.mssd(T, T, BOX, [np.eye(4)]) == 0.0
    assert M.mspd(T, T, BOX, [np.eye(4)], INTR) == 0.0


def test_a_known_offset_gives_its_distance():
    gt = _T(t=(0, 0, 500))
    est = _T(t=(7, 0, 500))
    assert M.mssd(est, gt, BOX, [np.eye(4)]) == pytest.approx(7.0)
    # a 7 mm shift moves a point at depth z by f * 7 / z px: most for the nearest corners (485 mm)
    assert M.mspd(est, gt, BOX, [np.eye(4)], INTR) == pytest.approx(300.0 * 7 / 485)
    # a rotation by 90 deg about z moves the corner (40, 25) to (-25, 40): the max is that distance
    est = gt @ _T(_rot([0, 0, 1], 90))
    assert M.mssd(est, gt, BOX, [np.eye(4)]) == pytest.approx(np.hypot(65, 15))


def test_a_symmetric_object_posed_at_its_symmetry_is_correct():
    gt = _T(_rot([0, 1, 0], 30), (0, 0, 700))
    est = gt @ BOX_SYMMETRY
    assert M.mssd(est, gt, BOX, [np.eye(4)]) == pytest.approx(2 * np.hypot(40, 25))   # without the symmetry
    assert M.mssd(est, gt, BOX, [np.eye(4), BOX_SYMMETRY]) == pytest.approx(0.0, abs=1e-9)
    assert M.mspd(est, gt, BOX, [np.eye(4), BOX_SYMMETRY], INTR) == pytest.approx(0.0, abs=1e-9)


def test_symmetries_of_models_info():
    info = {"symmetries_discrete": [BOX_SYMMETRY.ravel().tolist()]}
    S = symmetry_transforms(info)
    assert len(S) == 2 and np.allclose(S[0], np.eye(4)) and np.allclose(S[1], BOX_SYMMETRY)
    cont = symmetry_transforms({"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]},
                               continuous_step_deg=10)
    assert len(cont) == 36
    assert all(np.allclose(T[:3, :3] @ [0, 0, 1], [0, 0, 1]) for T in cont)


def _box_mesh():
    import trimesh

    return trimesh.creation.box(extents=(80, 50, 30))


def _dist(mesh, T, intr=INTR):
    from kneenav_pipeline.lib.registration.model import mesh_raycaster, model_depth
    import trimesh

    z = model_depth(mesh_raycaster(mesh.vertices, mesh.faces), T, intr, trimesh.bounds.corners(mesh.bounds))
    return M.distance_map(z, intr), z


def test_vsd_zero_for_the_true_pose_and_one_when_far_off():
    mesh = _box_mesh()
    gt = _T(_rot([1, 0.3, 0], 35), (0, 0, 600))
    d_gt, z_gt = _dist(mesh, gt)
    d_test = M.distance_map(z_gt, INTR)                        # the test depth sees the object
    diameter = float(np.linalg.norm([80, 50, 30]))
    assert np.allclose(M.vsd(d_gt, d_gt, d_test, diameter), 0.0)
    # 60 mm nearer: every shared pixel differs by more than 0.5 x diameter (48 mm), at every tau
    d_far, _ = _dist(mesh, _T(gt[:3, :3], gt[:3, 3] - [0, 0, 60]))
    assert np.allclose(M.vsd(d_far, d_gt, d_test, diameter), 1.0)
    # 3 mm farther: below every tau x diameter (from 4.9 mm); only the silhouette pixels differ
    d_near, _ = _dist(mesh, _T(gt[:3, :3], gt[:3, 3] + [0, 0, 3]))
    e = M.vsd(d_near, d_gt, d_test, diameter)
    assert e[-1] < 0.1 and np.all(np.diff(e) <= 1e-12)


def test_recall_matches_each_instance_once_by_score():
    targets = [{"scene_id": 1, "im_id": 1, "obj_id": 3, "inst_count": 2}]
    # three estimates of two instances: only the best-scored two count (the third, perfect one
    # would be found at 0.1); the first takes instance 1, so the second has instance 2 at 0.25
    errors = {(1, 1, 3): ([0.9, 0.8, 0.1], [[0.2, 5.0], [0.3, 0.25], [0.0, 0.0]])}
    r = M.match_and_recall(errors, targets, [0.1, 0.22, 0.28])
    assert r.tolist() == [0.0, 0.5, 1.0]
    # a missing estimate counts as a miss
    assert M.match_and_recall({}, targets, [1.0]).tolist() == [0.0]


def test_results_csv_round_trip_and_bad_rows(tmp_path):
    T = _T(_rot([0, 1, 1], 20), (1.5, -2.25, 812.0))
    path = write_results_csv(tmp_path / "r.csv", [Estimate(2, 3, 5, 0.75, T, 1.25)])
    assert path.read_text().splitlines()[0] == "scene_id,im_id,obj_id,score,R,t,time"
    (e,) = read_results_csv(path)
    assert (e.scene_id, e.im_id, e.obj_id) == (2, 3, 5) and e.score == 0.75 and e.time_s == 1.25
    assert np.allclose(e.T_cam_model, T, atol=1e-6)
    bad = tmp_path / "bad.csv"
    bad.write_text("scene_id,im_id,obj_id,score,R,t,time\n2,3,5,0.5,1 0 0 0 1 0 0 0,0 0 1,1\n")
    with pytest.raises(InputError, match="line 2: R has 8 values"):
        read_results_csv(bad)


def make_box_dataset(root: Path, gt_poses: dict[int, np.ndarray]) -> Path:
    """A BOP dataset of box objects in one test image with depth, rendered from ``gt_poses``."""
    import cv2

    ds = root / "boxes"
    (ds / "models").mkdir(parents=True)
    info = {}
    meshes = {}
    import trimesh

    def blocks(parts):
        return trimesh.util.concatenate([trimesh.creation.box(extents=e, transform=trimesh.transformations
                                                              .translation_matrix(c)) for e, c in parts])

    # asymmetric block assemblies of BOP object sizes (about 100-150 mm)
    shapes = {1: [((90, 50, 30), (0, 0, 0)), ((30, 30, 40), (30, 10, 35)), ((20, 40, 20), (-35, -30, 0))],
              2: [((40, 40, 110), (0, 0, 0)), ((60, 20, 20), (30, 0, 45)), ((20, 30, 30), (0, -30, -40))]}
    for oid, parts in shapes.items():
        mesh = blocks(parts)
        mesh.export(ds / "models" / f"obj_{oid:06d}.ply")
        meshes[oid] = mesh
        info[str(oid)] = {"diameter": float(np.linalg.norm(mesh.extents)), "min_x": float(mesh.bounds[0, 0])}
    (ds / "models" / "models_info.json").write_text(json.dumps(info))
    scene = ds / "test" / "000001"
    (scene / "depth").mkdir(parents=True)
    (scene / "rgb").mkdir()
    K = [INTR.fx, 0, INTR.ppx, 0, INTR.fy, INTR.ppy, 0, 0, 1]
    (scene / "scene_camera.json").write_text(json.dumps({"7": {"cam_K": K, "depth_scale": 0.1}}))
    gt = [{"obj_id": oid, "cam_R_m2c": T[:3, :3].ravel().tolist(), "cam_t_m2c": T[:3, 3].tolist()}
          for oid, T in gt_poses.items()]
    (scene / "scene_gt.json").write_text(json.dumps({"7": gt}))
    (scene / "scene_gt_info.json").write_text(json.dumps({"7": [{"visib_fract": 1.0} for _ in gt]}))
    z = np.full((INTR.height, INTR.width), 900.0)                  # a table behind the objects
    for oid, T in gt_poses.items():
        _, zo = _dist(meshes[oid], T)
        z = np.where(zo > 0, np.minimum(z, zo), z)
    cv2.imwrite(str(scene / "depth" / "000007.png"), np.round(z / 0.1).astype(np.uint16))
    cv2.imwrite(str(scene / "rgb" / "000007.png"), np.full((INTR.height, INTR.width, 3), 128, np.uint8))
    targets = [{"scene_id": 1, "im_id": 7, "obj_id": oid, "inst_count": 1} for oid in gt_poses]
    (ds / "test_targets_bop19.json").write_text(json.dumps(targets))
    return ds


@pytest.fixture(scope="module")
def box_dataset(tmp_path_factory):
    poses = {1: _T(_rot([0, 0, 1], 25) @ _rot([1, 0, 0], 80), (-45, 0, 450)),
             2: _T(_rot([0, 0, 1], -20) @ _rot([1, 0.2, 0], 100), (50, 5, 480))}
    return make_box_dataset(tmp_path_factory.mktemp("bop"), poses), poses


def test_reader_on_a_constructed_dataset(box_dataset):
    root, poses = box_dataset
    ds = BopDataset(root)
    assert sorted(ds.objects) == [1, 2] and ds.scene_ids() == [1]
    (img,) = ds.images(1)
    assert img.im_id == 7 and (img.width, img.height) == (320, 240) and img.depth_scale == 0.1
    assert [g.obj_id for g in img.gt] == [1, 2] and np.allclose(img.gt[0].T_cam_model, poses[1])
    d = img.depth_mm()
    assert d.dtype == np.float32 and 400 < float(np.median(d[d < 899])) < 550
    assert ds.targets() == [{"scene_id": 1, "im_id": 7, "obj_id": o, "inst_count": 1} for o in (1, 2)]
    with pytest.raises(InputError, match="no test/ folder"):
        BopDataset(root / "models")


def test_kneenav_bop_oracle_then_bop_eval(box_dataset, tmp_path, capsys):
    from kneenav_pipeline.cli import main

    root, poses = box_dataset
    assert main(["bop", "--dataset", str(root), "--masks", "oracle", "--out", str(tmp_path)]) == 0
    printed = capsys.readouterr().out
    out = tmp_path / "kneenav-oracle_boxes-test.csv"           # named as BOP's toolkit reads it
    assert parse_result_name(out.name) == ("kneenav-oracle", "boxes", "test") and f"wrote {out}" in printed
    ests = {e.obj_id: e for e in read_results_csv(out)}
    assert sorted(ests) == [1, 2]
    ds = BopDataset(root)
    for oid, T in poses.items():      # within BOP's strictest MSSD threshold, 5 % of the diameter
        err = M.mssd(ests[oid].T_cam_model, T, np.asarray(ds.mesh(oid).vertices), [np.eye(4)])
        assert err < 0.05 * ds.objects[oid].diameter_mm
    line = next(x for x in printed.splitlines() if x.startswith("AR "))
    assert float(line.split()[1]) >= 0.9 and "AR_MSSD 1.000" in line and "on 2 targets in 1 images" in line
    assert main(["bop-eval", "--dataset", str(root), "--results", str(out)]) == 0
    # the CSV scores as the estimates did (its time column is rounded to 0.1 ms)
    assert capsys.readouterr().out.splitlines()[0].rsplit(";", 1)[0] == line.rsplit(";", 1)[0]
def test_synthetic_composites_label_the_front_most_object(box_dataset, tmp_path):
    import cv2
    import trimesh

    from kneenav_pipeline.lib.bop.estimate import ObjectModel, load_models
    from kneenav_pipeline.lib.bop.synthetic import render_scene, write_training_set
    from kneenav_pipeline.lib.registration.model import mesh_raycaster

    root, _ = box_dataset
    models = list(load_models(BopDataset(root), [1, 2]).values())
    cube = trimesh.creation.box(extents=(50, 50, 50))
    models.append(ObjectModel(3, cube, mesh_raycaster(cube.vertices, cube.faces), trimesh.bounds.corners(cube.bounds)))
    # the cube in front of object 1: the overlap is labelled as the cube (the nearer one)
    near, far = _T(t=(0, 0, 400)), _T(t=(0, 0, 700))
    rgb, index, depth = render_scene([models[0], models[2]], [far, near], INTR, np.array([0, 0, -1.0]))
    assert index[120, 160] == 1 and depth[120, 160] == pytest.approx(375.0, abs=0.5)
    assert (index == 0).any() and 0.3 < rgb[index == 1].mean() < 1.0
    bgs = tmp_path / "photos"
    bgs.mkdir()
    cv2.imwrite(str(bgs / "a.png"), np.full((120, 160, 3), 90, np.uint8))
    samples = write_training_set(models, INTR, [bgs / "a.png"], tmp_path / "syn", count=4)
    labels = np.stack([s.label for s in samples])
    assert labels.shape == (4, INTR.height, INTR.width) and labels.max() == 3     # class ids 1..3, beyond 2
    assert all(Path(s.image).is_file() for s in samples)


def test_kneenav_bop_model_masks_trains_once_then_loads(box_dataset, tmp_path, capsys):
    import cv2

    from kneenav_pipeline.cli import main
    from kneenav_pipeline.lib.segmentation.train import load_checkpoint

    root, _ = box_dataset
    bgs = tmp_path / "photos"
    bgs.mkdir()
    rng = np.random.default_rng(0)
    for k in range(3):
        cv2.imwrite(str(bgs / f"{k}.png"), cv2.GaussianBlur(rng.integers(0, 255, (120, 160, 3), dtype=np.uint8), (0, 0), 3))
    args = ["bop", "--dataset", str(root), "--masks", "model", "--out", str(tmp_path / "m_boxes-test.csv"),
            "--train-images", "6",
            "--epochs", "1", "--input-size", "64", "96", "--backgrounds", str(bgs)]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "training the mask network" in out and "mask IoU against the oracle masks" in out
    net, cfg, meta = load_checkpoint(tmp_path / "m_boxes-test.masknet")
    assert meta["obj_ids"] == [1, 2] and cfg.num_classes == 3 and meta["synthetic_images"] == 6
    assert main(args) == 0                                  # the second run loads it
    assert "training the mask network" not in capsys.readouterr().out
    assert read_results_csv(tmp_path / "m_boxes-test.csv") is not None


def test_result_names_follow_the_bop_toolkit_and_targets_choose_the_work(box_dataset, tmp_path, capsys):
    from kneenav_pipeline.cli import main

    assert result_file_name("kneenav-oracle", "lmo") == "kneenav-oracle_lmo-test.csv"
    assert parse_result_name("kneenav-oracle_lmo-test.csv") == ("kneenav-oracle", "lmo", "test")
    # the old name: BOP's toolkit read it as method "lmo", dataset "oracle" and no split
    with pytest.raises(InputError, match="method 'lmo'"):
        parse_result_name("lmo_oracle_kneenav.csv")
    with pytest.raises(ValueError, match="underscore"):
        result_file_name("kneenav_oracle", "lmo")
    with pytest.raises(InputError, match="METHOD_DATASET-SPLIT"):
        parse_result_name("results.csv")
    root, _ = box_dataset
    assert main(["bop", "--dataset", str(root), "--masks", "oracle", "--out", str(tmp_path / "res.csv")]) == 2
    assert "METHOD_DATASET-SPLIT" in capsys.readouterr().err
    # a targets file with object 2 only: object 1 is not estimated
    only = tmp_path / "targets_obj2.json"
    only.write_text(json.dumps([{"scene_id": 1, "im_id": 7, "obj_id": 2, "inst_count": 1}]))
    assert main(["bop", "--dataset", str(root), "--masks", "oracle", "--out", str(tmp_path),
                 "--targets-file", str(only)]) == 0
    assert [e.obj_id for e in read_results_csv(tmp_path / "kneenav-oracle_boxes-test.csv")] == [2]
    capsys.readouterr()
    none = tmp_path / "targets_elsewhere.json"
    none.write_text(json.dumps([{"scene_id": 9, "im_id": 1, "obj_id": 2, "inst_count": 1}]))
    assert main(["bop", "--dataset", str(root), "--masks", "oracle", "--out", str(tmp_path),
                 "--targets-file", str(none)]) == 2
    assert "none of the 1 targeted images" in capsys.readouterr().err


@pytest.mark.skipif(not LMO.is_dir(), reason="../shared/data/bop/lmo_sample is absent")
def test_lmo_ground_truth_scores_one_and_a_shifted_pose_less():
    from kneenav_pipeline.lib.bop.evaluate import evaluate

    ds = BopDataset(LMO)
    img = next(im for im in ds.images(2) if im.depth_path is not None)
    gt = [Estimate(2, img.im_id, g.obj_id, 1.0, g.T_cam_model, 0.5) for g in img.gt]
    s = evaluate(ds, gt)
    assert (s.targets, s.images) == (8, 1)
    assert s.ar_mssd == s.ar_mspd == s.ar_vsd == 1.0
    # 15 mm along x on every object: MSSD correct from 15/diameter on, so recall drops
    shifted = [Estimate(e.scene_id, e.im_id, e.obj_id, 1.0, _T(t=(15, 0, 0)) @ e.T_cam_model) for e in gt]
    s2 = evaluate(ds, shifted)
    assert 0.3 < s2.ar_mssd < 1.0 and s2.ar_mspd < 1.0 and s2.ar_vsd < 1.0
