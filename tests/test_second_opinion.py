"""Second opinions on ambiguous answers (fragment folders): another back-end's answer for the
same pair makes an ambiguous answer an edge where the two agree, and nothing where they do
not."""
import numpy as np
import open3d as o3d
import pytest

from conftest import require_shared
from pipelines.reconstruction.config import load_config
from pipelines.reconstruction.registration import (SECOND_OPINION_TOLERANCE,
                                                   second_opinion_verdict)

PAIR = "pointdsc_demo_redkitchen_0moved-1"     # real 3DMatch pair that KISS-Matcher registers


def _guess(transformation: np.ndarray) -> dict:
    return {"source": 0, "target": 1, "transformation": transformation, "kept": False,
            "guess": "ambiguous", "reason": "ambiguous: another alignment puts 0.90 as much of "
                                            "the source onto the target"}


def test_kiss_matchers_answer_confirms_the_right_alignment_and_not_a_shifted_one():
    pytest.importorskip("kiss_matcher")
    from o3d_geotr.baselines import registration_kiss_matcher
    folder = require_shared("data", "real_validation", PAIR)
    source, target = (o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.load(folder / name)))
                      for name in ("source.npy", "target.npy"))
    truth = np.loadtxt(folder / "gt.txt")
    answer = np.asarray(registration_kiss_matcher(source, target, voxel_size=0.05).transformation)
    centre = source.get_center()
    right = second_opinion_verdict(_guess(truth), answer, "kiss-matcher", centre)
    assert right["kept"] and right["guess"] == ""
    assert right["second_opinion"]["backend"] == "kiss-matcher"
    assert right["second_opinion"]["deviation"] <= SECOND_OPINION_TOLERANCE
    assert right["reason"].endswith("a second opinion confirms it")
    shifted = truth.copy()
    shifted[:3, 3] += [0.8, 0.0, 0.0]                 # one cupboard along the counter
    wrong = second_opinion_verdict(_guess(shifted), answer, "kiss-matcher", centre)
    assert not wrong["kept"] and wrong["guess"] == "ambiguous"
    assert wrong["second_opinion"]["deviation"] > 0.7
    assert "kiss-matcher's own answer differs by" in wrong["reason"]


def test_second_opinion_names_a_back_end_or_none():
    config = load_config(None, {})
    assert config.registration.second_opinion == "none"
    assert load_config(None, {"second_opinion": "kiss-matcher"}).registration.second_opinion == "kiss-matcher"
    with pytest.raises(ValueError, match="second_opinion 'kiss' is not one of"):
        config.replace(second_opinion="kiss")


def test_a_fragment_pair_joined_by_a_second_opinion(tmp_path):
    """Real 3DMatch fragments 7 and 10 as a fragment folder: GeoTransformer's answer is
    ambiguous (0.94 > max_ambiguity), so by default fragment 1 is not placed; with
    KISS-Matcher's agreeing answer the pair is an edge, and the placement is the truth's."""
    pytest.importorskip("kiss_matcher")
    from pipelines.reconstruction import reconstruct
    folder = require_shared("data", "real_validation", "7-scenes-redkitchen_7-10")
    fragments = tmp_path / "fragments"
    fragments.mkdir()
    for i, name in enumerate(("target.npy", "source.npy")):          # fragment 7, then 10
        o3d.io.write_point_cloud(str(fragments / f"cloud_bin_{i}.ply"), o3d.geometry.PointCloud(
            o3d.utility.Vector3dVector(np.load(folder / name))))
    plain = reconstruct(fragments, tmp_path / "plain", {"render_preview": False})
    asked = reconstruct(fragments, tmp_path / "asked", {"render_preview": False,
                                                        "second_opinion": "kiss-matcher"})
    (guess,), (edge,) = (report["stages"]["registration"]["edges"] for report in (plain, asked))
    assert not guess["kept"] and "second_opinion" not in guess
    assert len(plain["stages"]["registration"]["fragments_not_placed"]) == 1
    assert edge["kept"] and edge["second_opinion"]["backend"] == "kiss-matcher"
    assert asked["stages"]["registration"]["fragments_not_placed"] == []
    truth = np.linalg.inv(np.loadtxt(folder / "gt.txt"))          # fragment 7 -> fragment 10
    estimate = np.asarray(edge["transformation"])
    error = estimate @ np.linalg.inv(truth)
    centre = np.append(np.load(folder / "target.npy").mean(axis=0), 1.0)
    assert np.degrees(np.arccos((np.trace(error[:3, :3]) - 1) / 2)) < 5
    assert np.linalg.norm((estimate - truth) @ centre) < 0.1
