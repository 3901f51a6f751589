"""Depth evaluation: known metric values, masks, crops, file loading, errors, CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

from undeepvo.cli import main
from undeepvo.data.kitti import write_depth_png
from undeepvo.errors import DataError
from undeepvo.evaluation.depth import (
    crop_mask,
    depth_errors,
    evaluate_depth_arrays,
    evaluate_depth_files,
    evaluate_depth_image,
    load_depth_frames,
    resize_bilinear,
    valid_mask,
)
from undeepvo.evaluation.report import format_depth_table


def gt_map(height: int = 24, width: int = 40, seed: int = 0) -> np.ndarray:
    """Depths in [2, 20] m (so 4x stays under the 80 m clip) with invalid (0) pixels, like sparse LiDAR."""
    rng = np.random.default_rng(seed)
    depth = rng.uniform(2.0, 20.0, size=(height, width)).astype(np.float32)
    depth[rng.random((height, width)) < 0.3] = 0.0
    return depth


# ---------------------------------------------------------------------------------------------
# Metrics
# ---------------------------------------------------------------------------------------------


def test_perfect_prediction():
    gt = gt_map()
    result = evaluate_depth_image(gt, gt.copy())
    assert result["abs_rel"] == 0 and result["sq_rel"] == 0 and result["rmse"] == 0 and result["rmse_log"] == 0
    assert result["a1"] == result["a2"] == result["a3"] == 1.0
    assert result["valid_pixels"] == int((gt > 0).sum())


def test_twice_too_far():
    gt = gt_map()
    result = evaluate_depth_image(gt, 2 * gt)
    g = gt[gt > 0].astype(np.float64)
    assert result["abs_rel"] == pytest.approx(1.0)
    assert result["sq_rel"] == pytest.approx(np.mean(g))  # (g - 2g)^2 / g = g
    assert result["rmse"] == pytest.approx(np.sqrt(np.mean(g**2)))
    assert result["rmse_log"] == pytest.approx(np.log(2.0))
    assert result["a1"] == 0 and result["a2"] == 0 and result["a3"] == 0  # 2 > 1.25^3 = 1.953
    assert result["scale"] == 1.0


def test_median_scaling_removes_a_global_scale_and_reports_it():
    gts = [gt_map(seed=1), gt_map(seed=2)]
    preds = [2 * gts[0], 4 * gts[1]]
    result = evaluate_depth_arrays(gts, preds, median_scaling=True)
    assert result["metrics"]["abs_rel"] == pytest.approx(0.0, abs=1e-6)
    assert result["metrics"]["a1"] == 1.0
    assert result["scaling"]["median_scaling"] is True
    assert result["scaling"]["scale_mean"] == pytest.approx((0.5 + 0.25) / 2)
    assert result["scaling"]["scale_std"] == pytest.approx(0.125)
    unscaled = evaluate_depth_arrays(gts, preds)
    assert unscaled["scaling"] == {"median_scaling": False, "scale_mean": 1.0, "scale_std": 0.0}
    assert unscaled["metrics"]["abs_rel"] == pytest.approx((1.0 + 3.0) / 2)


def test_depth_errors_hand_values():
    errors = depth_errors(np.array([1.0, 2.0, 4.0]), np.array([1.0, 3.0, 4.0]))
    assert errors["abs_rel"] == pytest.approx((0 + 0.5 + 0) / 3)
    assert errors["sq_rel"] == pytest.approx((0 + 0.5 + 0) / 3)
    assert errors["rmse"] == pytest.approx(np.sqrt(1 / 3))
    assert errors["a1"] == pytest.approx(2 / 3) and errors["a2"] == 1.0  # 1.5 < 1.5625


def test_valid_range_is_open_below_closed_above_and_predictions_are_clipped():
    gt = np.array([[0.0, 1e-3, 0.5, 80.0, 80.5, np.nan]], dtype=np.float32)
    np.testing.assert_array_equal(valid_mask(gt)[0], [False, False, True, True, False, False])
    pred = np.array([[5.0, 5.0, 0.0, 200.0, 5.0, 5.0]], dtype=np.float32)
    result = evaluate_depth_image(gt, pred)
    # 0 -> clipped to 1e-3 against 0.5; 200 -> clipped to 80, exact
    assert result["valid_pixels"] == 2
    assert result["abs_rel"] == pytest.approx(((0.5 - 1e-3) / 0.5 + 0.0) / 2, rel=1e-6)


def test_images_weigh_the_same_whatever_their_pixel_count():
    big, small = np.full((10, 10), 10.0), np.zeros((10, 10))
    small[0, 0] = 10.0
    result = evaluate_depth_arrays([big, small], [big, 2 * small])
    assert result["valid_pixels"] == 101
    assert result["metrics"]["abs_rel"] == pytest.approx(0.5)  # (0 + 1) / 2, not 1 / 101


def test_bands_pool_the_pixels_of_all_images_by_gt_distance():
    # Two images; the far band 20 % too near, the middle one 10 % too far, the near one exact.
    near = np.array([[2.0, 5.0, 10.0]])  # 10 m exactly is in (0, 10]
    mid = np.array([[12.0, 25.0, 30.0]])
    far = np.array([[50.0, 60.0, 80.0]])
    gts = [np.concatenate([near, mid], 1), np.concatenate([far, np.zeros((1, 3))], 1)]
    factor = [np.concatenate([np.ones((1, 3)), [[1.0, 1.1, 1.1]]], 1), np.concatenate([0.8 * np.ones((1, 3)), np.ones((1, 3))], 1)]
    result = evaluate_depth_arrays(gts, [g * f for g, f in zip(gts, factor)])
    bands = {(b["min_m"], b["max_m"]): b for b in result["bands"]}
    assert list(bands) == [(0.0, 10.0), (10.0, 20.0), (20.0, 40.0), (40.0, 80.0)]
    assert [b["pixels"] for b in bands.values()] == [3, 1, 2, 3]
    assert sum(b["share"] for b in bands.values()) == pytest.approx(1.0)
    assert bands[(0.0, 10.0)]["abs_rel"] == 0.0 and bands[(0.0, 10.0)]["median_ratio"] == pytest.approx(1.0, abs=1e-3)
    assert bands[(10.0, 20.0)]["abs_rel"] == 0.0
    assert bands[(20.0, 40.0)]["abs_rel"] == pytest.approx(0.1) and bands[(20.0, 40.0)]["median_ratio"] == pytest.approx(1.1, rel=1e-3)
    assert bands[(40.0, 80.0)]["abs_rel"] == pytest.approx(0.2) and bands[(40.0, 80.0)]["median_ratio"] == pytest.approx(0.8, rel=1e-3)
    table = format_depth_table(result)
    assert "by GT distance" in table and "40 - 80" in table and "0.800" in table


def test_bands_end_at_max_depth_and_an_empty_band_has_no_ratio():
    gt = np.array([[3.0, 4.0, 25.0]])
    result = evaluate_depth_arrays([gt], [gt * 1.5], max_depth=30.0)
    assert [(b["min_m"], b["max_m"]) for b in result["bands"]] == [(0.0, 10.0), (10.0, 20.0), (20.0, 30.0)]
    empty = result["bands"][1]
    assert empty["pixels"] == 0 and empty["abs_rel"] is None and empty["median_ratio"] is None
    assert result["bands"][2]["median_ratio"] == pytest.approx(1.2, rel=1e-3)  # 37.5 m clipped to 30
    assert "n/a" in format_depth_table(result)


def test_image_without_valid_pixel_is_skipped_and_listed():
    gt = gt_map()
    result = evaluate_depth_arrays([gt, np.zeros_like(gt)], [gt, gt], names=["a", "b"])
    assert result["num_images"] == 1 and result["skipped_images"] == ["b"]
    with pytest.raises(DataError, match="no image with a valid GT pixel"):
        evaluate_depth_arrays([np.zeros((4, 4))], [np.ones((4, 4))])


def test_crops_match_monodepth_boxes():
    mask = crop_mask(375, 1242, "garg")
    rows, cols = np.nonzero(mask.any(axis=1))[0], np.nonzero(mask.any(axis=0))[0]
    # int(0.40810811 * 375) = 153, int(0.99189189 * 375) = 371,
    # int(0.03594771 * 1242) = 44, int(0.96405229 * 1242) = 1197
    assert (rows[0], rows[-1] + 1, cols[0], cols[-1] + 1) == (153, 371, 44, 1197)
    mask = crop_mask(375, 1242, "eigen")
    rows, cols = np.nonzero(mask.any(axis=1))[0], np.nonzero(mask.any(axis=0))[0]
    assert (rows[0], rows[-1] + 1, cols[0], cols[-1] + 1) == (124, 342, 44, 1197)
    assert crop_mask(5, 6, None).all()
    with pytest.raises(ValueError, match="crop"):
        crop_mask(5, 6, "square")


def test_crop_excludes_errors_outside_it():
    gt = np.full((100, 100), 10.0, dtype=np.float32)
    pred = gt.copy()
    pred[:20] = 20.0  # wrong only in the sky rows, outside the garg crop (starts at row 40)
    assert evaluate_depth_image(gt, pred)["abs_rel"] > 0.1
    cropped = evaluate_depth_image(gt, pred, crop="garg")
    assert cropped["abs_rel"] == 0.0 and cropped["valid_pixels"] == int(crop_mask(100, 100, "garg").sum())


def test_resize_bilinear_uses_half_pixel_centres():
    out = resize_bilinear(np.array([[0.0, 1.0]], dtype=np.float32), 1, 4)
    np.testing.assert_allclose(out, [[0.0, 0.25, 0.75, 1.0]])
    const = resize_bilinear(np.full((3, 5), 7.0, dtype=np.float32), 8, 11)
    np.testing.assert_allclose(const, 7.0)


# ---------------------------------------------------------------------------------------------
# Files
# ---------------------------------------------------------------------------------------------


def write_pairs(tmp_path, count: int = 3, shape=(24, 40)):
    """KITTI PNG GT in gt/, float .npy predictions (10 % too far) in pred/, named like infer's output."""
    gts = []
    for i in range(count):
        gt = gt_map(*shape, seed=i)
        (tmp_path / "gt").mkdir(exist_ok=True)
        (tmp_path / "pred").mkdir(exist_ok=True)
        write_depth_png(tmp_path / "gt" / f"{i:06d}.png", gt)
        np.save(tmp_path / "pred" / f"{i:06d}.npy", (gt * 1.1).astype(np.float32))
        gts.append(np.round(gt * 256) / 256)
    return gts


def test_folders_of_png_and_npy(tmp_path):
    write_pairs(tmp_path)
    np.save(tmp_path / "pred" / "999999.npy", np.ones((24, 40), np.float32))  # no GT: ignored
    result = evaluate_depth_files(tmp_path / "gt", tmp_path / "pred")
    assert result["num_images"] == 3 and result["unused_predictions"] == 1
    assert result["metrics"]["abs_rel"] == pytest.approx(0.1, rel=1e-3)
    assert result["metrics"]["a1"] == 1.0
    assert "no scaling" in format_depth_table(result)


def test_npz_inputs(tmp_path):
    gts = [gt_map(seed=i) for i in range(2)]
    np.savez(tmp_path / "gt.npz", depth=np.stack(gts))
    np.savez(tmp_path / "pred.npz", **{"000000": gts[0] * 2, "000001": gts[1][None] * 2})  # (1, H, W) accepted
    frames = load_depth_frames(tmp_path / "gt.npz")
    assert frames.names == ["000000", "000001"]
    result = evaluate_depth_files(tmp_path / "gt.npz", tmp_path / "pred.npz")
    assert result["metrics"]["abs_rel"] == pytest.approx(1.0)


def test_size_mismatch_names_both_files_unless_resizing(tmp_path):
    write_pairs(tmp_path, count=1)
    gt = gt_map(seed=0)
    np.save(tmp_path / "pred" / "000000.npy", np.full((12, 20), 10.0, np.float32))
    with pytest.raises(DataError, match=r"pred/000000\.npy: prediction is 20x12 but its GT .*gt/000000\.png is 40x24"):
        evaluate_depth_files(tmp_path / "gt", tmp_path / "pred")
    result = evaluate_depth_files(tmp_path / "gt", tmp_path / "pred", resize_pred=True)
    assert result["resize_pred"] is True and result["num_images"] == 1
    valid = gt > 0
    expected = np.mean(np.abs(np.round(gt[valid] * 256) / 256 - 10.0) / (np.round(gt[valid] * 256) / 256))
    assert result["metrics"]["abs_rel"] == pytest.approx(expected, rel=1e-5)


def test_missing_prediction_is_named(tmp_path):
    write_pairs(tmp_path, count=3)
    (tmp_path / "pred" / "000001.npy").unlink()
    with pytest.raises(DataError, match=r"no prediction for 1 of 3 GT frames \(000001\).*gt/000001\.png"):
        evaluate_depth_files(tmp_path / "gt", tmp_path / "pred")


def test_corrupt_png_is_named(tmp_path):
    write_pairs(tmp_path, count=2)
    (tmp_path / "gt" / "000001.png").write_bytes(b"\x89PNG not really")
    with pytest.raises(DataError, match=r"gt/000001\.png: unreadable or corrupt depth PNG"):
        evaluate_depth_files(tmp_path / "gt", tmp_path / "pred")


def test_non_finite_prediction_and_bad_shapes(tmp_path):
    write_pairs(tmp_path, count=1)
    bad = np.full((24, 40), 5.0, np.float32)
    bad[3, 4] = np.nan
    np.save(tmp_path / "pred" / "000000.npy", bad)
    with pytest.raises(DataError, match="000000: prediction has non-finite values"):
        evaluate_depth_files(tmp_path / "gt", tmp_path / "pred")
    np.save(tmp_path / "pred" / "000000.npy", np.ones((2, 24, 40), np.float32))
    with pytest.raises(DataError, match=r"000000\.npy: expected a \(H, W\) depth map, got shape \(2, 24, 40\)"):
        evaluate_depth_files(tmp_path / "gt", tmp_path / "pred")


def test_empty_or_mixed_folders(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match="no depth maps"):
        load_depth_frames(tmp_path / "empty")
    write_pairs(tmp_path, count=1)
    np.save(tmp_path / "gt" / "extra.npy", np.ones((2, 2)))
    with pytest.raises(DataError, match="both .npy and .png"):
        load_depth_frames(tmp_path / "gt")
    with pytest.raises(DataError, match="not found"):
        load_depth_frames(tmp_path / "nowhere")


# ---------------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------------


def test_cli_eval_depth_writes_json(tmp_path, capsys):
    write_pairs(tmp_path, count=2, shape=(60, 80))
    out = tmp_path / "depth.json"
    code = main(["eval", "depth", "--gt", str(tmp_path / "gt"), "--pred", str(tmp_path / "pred"),
                 "--median-scaling", "--crop", "garg", "--json", str(out)])
    assert code == 0
    printed = capsys.readouterr().out
    assert "median scaling" in printed and "crop garg" in printed and "abs_rel" in printed
    result = json.loads(out.read_text())
    assert result["num_images"] == 2 and result["crop"] == "garg"
    assert result["scaling"]["median_scaling"] is True
    assert result["scaling"]["scale_mean"] == pytest.approx(1 / 1.1, rel=1e-3)
    assert result["metrics"]["abs_rel"] == pytest.approx(0.0, abs=1e-3)
    assert result["valid_pixels"] > 0
    assert set(result["metrics"]) == {"abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3"}


def test_cli_eval_depth_error_is_one_line(tmp_path, capsys):
    write_pairs(tmp_path, count=1)
    np.save(tmp_path / "pred" / "000000.npy", np.ones((5, 5), np.float32))
    assert main(["eval", "depth", "--gt", str(tmp_path / "gt"), "--pred", str(tmp_path / "pred")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("undeepvo eval: error:") and "5x5" in err and "40x24" in err
