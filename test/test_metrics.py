"""Grounding metrics and their CLIs on cases whose answer is known by construction."""
import json
import logging
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_boxes import shapely_ious

from models.classes import SUPER_CLASSES, class_index
from training import classes
from training.metrics import evaluate_predictions, load_json_list, per_command_results, upper_bound

REPO = Path(__file__).resolve().parents[1]
RESULT_KEYS = {"bev_ap", "3d_ap", "per_class", "class_mean", "by_tag", "num_commands", "missing_predictions"}
AP_KEYS = {"A", "B"}


def ann(token, category="car", center=(10.0, 0.0, 0.0), size=(2.0, 3.0, 2.0), yaw=0.0, tags=()):
    return {"command_token": token, "command": f"command {token}", "category": category, "center": list(center),
            "size": list(size), "yaw": yaw, "tags": list(tags)}


def pred(token, center=(10.0, 0.0, 0.0), size=(2.0, 3.0, 2.0), yaw=0.0, score=1.0):
    return {"command_token": token, "center": list(center), "size": list(size), "yaw": yaw, "score": score}


def shifted(a, dx=0.0, dz=0.0, yaw=None):
    """Prediction = the annotated box moved by dx along x (its length axis at yaw 0) and dz up."""
    c = a["center"]
    return pred(a["command_token"], (c[0] + dx, c[1], c[2] + dz), a["size"], a["yaw"] if yaw is None else yaw)


# --- classes -------------------------------------------------------------------------------------

def test_super_classes_and_table1_thresholds():
    assert SUPER_CLASSES == ("car", "truck", "construction_vehicle", "bus", "trailer", "barrier",
                             "motorcycle", "bicycle", "pedestrian", "traffic_cone")
    a, b = classes.IOU_THRESHOLDS["A"], classes.IOU_THRESHOLDS["B"]
    assert [a[c] for c in SUPER_CLASSES] == [0.5] * 5 + [0.25] * 5
    assert [b[c] for c in SUPER_CLASSES] == [0.7] * 5 + [0.5, 0.5, 0.5, 0.3, 0.3]
    assert classes.iou_threshold("bicycle", "B") == 0.5
    with pytest.raises(ValueError, match="unknown super class 'bike'"):
        classes.iou_threshold("bike", "A")
    with pytest.raises(ValueError, match="IoU threshold type 'C'"):
        classes.iou_threshold("car", "C")


def test_to_super_class_on_nuscenes_categories():
    assert classes.to_super_class("vehicle.bus.bendy") == "bus"
    assert classes.to_super_class("human.pedestrian.police_officer") == "pedestrian"
    assert classes.to_super_class("movable_object.trafficcone") == "traffic_cone"
    assert classes.to_super_class("vehicle.construction") == "construction_vehicle"
    # The devkit leaves these out of detection: so does the paper's evaluation.
    assert classes.to_super_class("human.pedestrian.stroller") is None
    assert classes.to_super_class("animal") is None
    assert class_index("traffic_cone") == 9


# --- evaluate_predictions ------------------------------------------------------------------------

def test_exact_boxes_score_100():
    anns = [ann("a", yaw=0.4), ann("b", "pedestrian", (3.0, 4.0, -1.0), (0.6, 0.7, 1.7), -2.0, ["far"])]
    result = evaluate_predictions([shifted(a) for a in anns], anns)
    assert set(result) == RESULT_KEYS
    assert result["bev_ap"] == {"A": 100.0, "B": 100.0} and result["3d_ap"] == {"A": 100.0, "B": 100.0}
    assert result["num_commands"] == 2 and result["missing_predictions"] == 0


def test_threshold_is_strict():
    """Car 2 x 3 m, shifted dx along its length: BEV IoU = (3 - dx) / (3 + dx); 0.5 at dx = 1."""
    base = ann("t")
    rows = per_command_results([shifted(base, dx=1.0)], [base])
    assert rows[0]["bev_iou"] == 0.5  # exactly at the Type A threshold ...
    assert rows[0]["correct"]["bev"]["A"] is False  # ... is not "larger than"
    above = per_command_results([shifted(base, dx=1.0 - 1e-6)], [base])[0]
    below = per_command_results([shifted(base, dx=1.0 + 1e-6)], [base])[0]
    assert above["correct"]["bev"] == {"A": True, "B": False}
    assert below["correct"]["bev"] == {"A": False, "B": False}
    # Type B (0.7) for the car: (3 - dx) / (3 + dx) = 0.7 at dx = 9 / 17.
    near_b = 9 / 17
    assert per_command_results([shifted(base, dx=near_b - 1e-6)], [base])[0]["correct"]["bev"]["B"] is True
    assert per_command_results([shifted(base, dx=near_b + 1e-6)], [base])[0]["correct"]["bev"]["B"] is False


def test_3d_ap_depends_on_height_only_through_vertical_overlap():
    """Same footprint (BEV IoU 1), pedestrian h = 2 shifted dz: 3D IoU = (2 - dz) / (2 + dz)."""
    base = ann("p", "pedestrian", size=(0.8, 0.8, 2.0))
    dz_b = 2 * 0.7 / 1.3  # 3D IoU 0.3 = pedestrian Type B threshold
    ok = per_command_results([shifted(base, dz=dz_b - 1e-6)], [base])[0]
    bad = per_command_results([shifted(base, dz=dz_b + 1e-6)], [base])[0]
    assert ok["bev_iou"] == pytest.approx(1.0) and bad["bev_iou"] == pytest.approx(1.0)
    assert ok["iou3d"] == pytest.approx(0.3, abs=1e-6)
    assert ok["correct"]["3d"] == {"A": True, "B": True}
    assert bad["correct"]["3d"] == {"A": True, "B": False}  # 0.3 - eps still > 0.25 (Type A)
    assert bad["correct"]["bev"] == {"A": True, "B": True}


def test_missing_predictions_count_as_wrong():
    anns = [ann(t) for t in "abcd"]
    result = evaluate_predictions([shifted(anns[0]), shifted(anns[2])], anns)
    assert result["missing_predictions"] == 2 and result["num_commands"] == 4
    assert result["bev_ap"] == {"A": 50.0, "B": 50.0}
    assert evaluate_predictions([], anns)["bev_ap"] == {"A": 0.0, "B": 0.0}


def test_unknown_tokens_ignored_with_warning(caplog):
    anns = [ann("a"), ann("b")]
    with caplog.at_level(logging.WARNING, logger="training.metrics"):
        result = evaluate_predictions([shifted(anns[0]), pred("stranger"), pred("other")], anns)
    assert result["bev_ap"]["A"] == 50.0 and result["missing_predictions"] == 1
    assert "ignoring 2 entries" in caplog.text and "'stranger'" in caplog.text


@pytest.mark.parametrize("good_first", [True, False])
def test_duplicate_predictions_keep_highest_score(caplog, good_first):
    a = ann("a")
    good = dict(shifted(a), score=0.9)
    bad = dict(shifted(a, dx=2.5), score=0.2)
    preds = [good, bad] if good_first else [bad, good]
    with caplog.at_level(logging.WARNING, logger="training.metrics"):
        result = evaluate_predictions(preds, [a])
    assert result["bev_ap"]["B"] == 100.0
    assert "several entries" in caplog.text


def test_per_class_class_mean_and_by_tag():
    cars = [ann(f"car{i}", tags=["color"] if i < 2 else ["side"]) for i in range(3)]
    peds = [ann("ped0", "pedestrian", size=(0.6, 0.6, 1.8), tags=["color", "far"])]
    preds = [shifted(cars[0]), shifted(cars[1], dx=5.0), shifted(cars[2]), shifted(peds[0])]
    result = evaluate_predictions(preds, cars + peds)
    assert list(result["per_class"]) == ["car", "pedestrian"]  # SUPER_CLASSES order, present ones only
    car = result["per_class"]["car"]
    assert car["count"] == 3
    assert car["bev_ap"]["A"] == pytest.approx(200 / 3) and car["3d_ap"]["B"] == pytest.approx(200 / 3)
    assert result["per_class"]["pedestrian"] == {"count": 1, "bev_ap": {"A": 100.0, "B": 100.0},
                                                 "3d_ap": {"A": 100.0, "B": 100.0}}
    assert result["bev_ap"]["A"] == 75.0  # over commands
    assert result["class_mean"]["bev_ap"]["A"] == pytest.approx((200 / 3 + 100) / 2)  # over classes
    assert set(result["by_tag"]) == {"color", "far", "side"}
    color = result["by_tag"]["color"]
    assert color["count"] == 3 and color["bev_ap"]["A"] == pytest.approx(200 / 3)
    assert result["by_tag"]["far"]["bev_ap"]["A"] == 100.0 and result["by_tag"]["side"]["count"] == 1


def test_ap_matches_shapely_oracle_on_random_predictions():
    """AP from noisy predictions equals a direct count with shapely IoUs and Table 1."""
    rng = np.random.default_rng(7)
    cats = rng.choice(SUPER_CLASSES, 60)
    anns, preds, want = [], [], {("bev", t): 0 for t in "AB"} | {("3d", t): 0 for t in "AB"}
    for k, c in enumerate(cats):
        size = rng.uniform(0.5, 5, 3)
        center = rng.uniform(-30, 30, 3)
        yaw = rng.uniform(-math.pi, math.pi)
        a = ann(f"t{k}", c, center, size, yaw)
        p = pred(f"t{k}", center + rng.normal(0, 0.3, 3), size * rng.uniform(0.8, 1.2, 3), yaw + rng.normal(0, 0.3))
        anns.append(a)
        preds.append(p)
        bev, i3d = shapely_ious(np.r_[p["center"], p["size"], p["yaw"]], np.r_[a["center"], a["size"], a["yaw"]])
        for t in "AB":
            want["bev", t] += bev > classes.IOU_THRESHOLDS[t][c]
            want["3d", t] += i3d > classes.IOU_THRESHOLDS[t][c]
    result = evaluate_predictions(preds, anns)
    for t in "AB":
        assert result["bev_ap"][t] == pytest.approx(100 * want["bev", t] / 60)
        assert result["3d_ap"][t] == pytest.approx(100 * want["3d", t] / 60)
    assert 0 < result["3d_ap"]["B"] < result["bev_ap"]["A"] < 100  # the noise makes it non-trivial


@pytest.mark.parametrize("bad, match", [
    ({"category": "vehicle.car"}, "'category' must be one of"),
    ({"size": [2.0, 0.0, 1.0]}, "must be positive"),
    ({"center": [1.0, 2.0]}, r"'center' must be \[x, y, z\]"),
    ({"yaw": float("nan")}, "must be finite"),
    ({"command_token": ""}, "'command_token' must be a non-empty string"),
])
def test_bad_annotations_raise_naming_the_entry(bad, match):
    with pytest.raises(ValueError, match=match):
        evaluate_predictions([], [ann("ok"), dict(ann("x"), **bad)], annotation_source="ANN.json")
    with pytest.raises(ValueError, match="ANN.json entry 1"):
        evaluate_predictions([], [ann("ok"), dict(ann("x"), **bad)], annotation_source="ANN.json")


def test_duplicate_annotation_tokens_and_empty_annotations_rejected():
    with pytest.raises(ValueError, match="more than once"):
        evaluate_predictions([], [ann("a"), ann("a")])
    with pytest.raises(ValueError, match="no annotations"):
        evaluate_predictions([], [])


def test_load_json_list_errors_name_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="predictions file not found: .*missing.json"):
        load_json_list(tmp_path / "missing.json", "predictions")
    broken = tmp_path / "broken.json"
    broken.write_text("[{")
    with pytest.raises(ValueError, match="broken.json is not valid JSON"):
        load_json_list(broken, "annotations")
    obj = tmp_path / "obj.json"
    obj.write_text("{}")
    with pytest.raises(ValueError, match="obj.json must hold a JSON list"):
        load_json_list(obj, "annotations")


# --- upper bound ---------------------------------------------------------------------------------

def test_upper_bound_found_counts():
    cars = [ann(f"c{i}") for i in range(4)]
    ped = ann("p", "pedestrian", size=(0.6, 0.6, 1.8))
    far = {"center": [50.0, 0.0, 0.0], "size": [2.0, 3.0, 2.0], "yaw": 0.0, "score": 0.99}

    def box(a, dx=0.0):
        return {"center": [a["center"][0] + dx, *a["center"][1:]], "size": a["size"], "yaw": 0.0, "score": 0.1}

    props = [
        {"command_token": "c0", "boxes": [far, box(cars[0])]},  # exact box among others: A and B
        {"command_token": "c1", "boxes": [box(cars[1], dx=0.6)]},  # IoU 2.4 / 3.6 = 0.67: A only
        {"command_token": "c2", "boxes": [far]},  # nothing covers it
        {"command_token": "p", "boxes": [box(ped, dx=0.33)]},  # IoU 0.27 / 0.93 = 0.29: A (0.25) not B (0.3)
        {"command_token": "unknown", "boxes": [far]},
    ]  # c3: no proposals at all
    result = upper_bound(props, cars + [ped])
    assert result["total"] == 5 and result["missing_proposals"] == 1
    assert result["found"] == {"A": 3, "B": 1}
    assert result["ratio"] == {"A": pytest.approx(0.6), "B": pytest.approx(0.2)}
    assert result["per_class"]["car"] == {"total": 4, "found": {"A": 2, "B": 1}, "ratio": {"A": 0.5, "B": 0.25}}
    assert result["per_class"]["pedestrian"]["found"] == {"A": 1, "B": 0}


def test_upper_bound_uses_bev_not_3d():
    a = ann("a", size=(2.0, 3.0, 2.0))
    lifted = {"center": [10.0, 0.0, 1.5], "size": [2.0, 3.0, 2.0], "yaw": 0.0, "score": 1.0}  # 3D IoU 0.14
    assert upper_bound([{"command_token": "a", "boxes": [lifted]}], [a])["found"] == {"A": 1, "B": 1}


# --- CLIs ----------------------------------------------------------------------------------------

def run_cli(module, *args):
    return subprocess.run([sys.executable, "-m", module, *map(str, args)], cwd=REPO, capture_output=True,
                          text=True, timeout=120)


def test_evaluate_cli_writes_the_exact_json_layout(tmp_path):
    anns = [ann("a", tags=["color"]), ann("b", "bus", size=(3.0, 11.0, 3.5)),
            ann("c", "traffic_cone", size=(0.4, 0.4, 1.0))]
    preds = [shifted(anns[0]), shifted(anns[1], dx=4.0), pred("zzz")]
    (tmp_path / "ann.json").write_text(json.dumps(anns))
    (tmp_path / "p.json").write_text(json.dumps(preds))
    out = tmp_path / "sub" / "out.json"
    proc = run_cli("training.evaluate", "--predictions", tmp_path / "p.json", "--annotations",
                   tmp_path / "ann.json", "--json", out)
    assert proc.returncode == 0, proc.stderr
    assert "BEV AP" in proc.stdout and "3D AP" in proc.stdout and "traffic_cone" in proc.stdout
    assert "zzz" in proc.stderr  # the ignored unknown token is reported
    result = json.loads(out.read_text())
    assert set(result) == RESULT_KEYS
    assert set(result["bev_ap"]) == set(result["3d_ap"]) == AP_KEYS
    assert set(result["class_mean"]) == {"bev_ap", "3d_ap"} and set(result["class_mean"]["3d_ap"]) == AP_KEYS
    assert list(result["per_class"]) == ["car", "bus", "traffic_cone"]
    for entry in list(result["per_class"].values()) + list(result["by_tag"].values()):
        assert set(entry) == {"count", "bev_ap", "3d_ap"}
        assert set(entry["bev_ap"]) == set(entry["3d_ap"]) == AP_KEYS
    assert result["num_commands"] == 3 and result["missing_predictions"] == 1
    # bus 11 m long shifted 4 m: IoU 7 / 15 = 0.47 < 0.5 -> wrong; only the car is right.
    assert result["bev_ap"]["A"] == pytest.approx(100 / 3)
    assert result["by_tag"] == {"color": {"count": 1, "bev_ap": {"A": 100.0, "B": 100.0},
                                          "3d_ap": {"A": 100.0, "B": 100.0}}}


def test_evaluate_cli_errors_and_help(tmp_path, capsys, caplog):
    """In-process through main(argv): the same code path as the CLI without a slow interpreter start."""
    from training import evaluate

    (tmp_path / "ann.json").write_text(json.dumps([ann("a", category="vehicle.car")]))
    (tmp_path / "p.json").write_text("[]")
    assert evaluate.main(["--predictions", str(tmp_path / "p.json"), "--annotations", str(tmp_path / "ann.json")]) == 2
    err = capsys.readouterr().err  # training.cli: one line "error: ..." on stderr
    assert "error: " in err and "ann.json entry 0" in err and "'category'" in err
    assert evaluate.main(["--predictions", str(tmp_path / "nope.json"), "--annotations",
                          str(tmp_path / "ann.json")]) == 2
    err = capsys.readouterr().err
    assert "predictions file not found" in err and "nope.json" in err
    with pytest.raises(SystemExit) as exit_info:
        evaluate.main(["--annotations", str(tmp_path / "ann.json")])
    assert exit_info.value.code == 2 and "--predictions" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:
        evaluate.main(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert exit_info.value.code == 0 and "IoU > the class threshold" in text and "pedestrian 0.3" in text


def test_upper_bound_cli(tmp_path, capsys):
    anns = [ann("a"), ann("b")]
    props = [{"command_token": "a", "boxes": [{"center": [10.0, 0.0, 0.0], "size": [2.0, 3.0, 2.0], "yaw": 0.0,
                                               "score": 0.5}]}]
    (tmp_path / "ann.json").write_text(json.dumps(anns))
    (tmp_path / "props.json").write_text(json.dumps(props))
    proc = run_cli("training.upper_bound", "--proposals", tmp_path / "props.json", "--annotations",
                   tmp_path / "ann.json", "--json", tmp_path / "ub.json")
    assert proc.returncode == 0, proc.stderr
    assert "Found" in proc.stdout and "Ratio" in proc.stdout
    result = json.loads((tmp_path / "ub.json").read_text())
    assert set(result) == {"found", "total", "ratio", "missing_proposals", "per_class"}
    assert result["found"] == {"A": 1, "B": 1} and result["total"] == 2 and result["ratio"] == {"A": 0.5, "B": 0.5}
    from training import upper_bound as cli

    with pytest.raises(SystemExit) as exit_info:
        cli.main(["--help"])
    assert exit_info.value.code == 0 and "BEV" in capsys.readouterr().out
