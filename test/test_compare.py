"""training.compare: Table 2 rows from run folders (names from configs, last eval record, benchmark ms)."""
from __future__ import annotations

import json

from training.compare import main, method_name
from training.metrics import evaluate_predictions


def _eval_record(step: int, shift: float) -> dict:
    """A real evaluate_predictions result: two cars, one prediction shifted by ``shift`` metres."""
    anns = [{"command_token": t, "category": "car", "center": [0.0, 10.0 * i, 0.0], "size": [2.0, 4.0, 1.5],
             "yaw": 0.0} for i, t in enumerate(("a", "b"))]
    preds = [dict(anns[0]), {**anns[1], "center": [shift, 10.0, 0.0]}]
    return {"type": "eval", "step": step, "split": "val", **evaluate_predictions(preds, anns)}


def _run(tmp_path, folder, config, records=(), eval_json=None):
    run = tmp_path / folder
    run.mkdir()
    (run / "config.json").write_text(json.dumps(config))
    lines = [json.dumps({"type": "train", "step": 1, "loss": 1.0})] + [json.dumps(r) for r in records]
    (run / "metrics.jsonl").write_text("\n".join(lines) + "\n")
    if eval_json is not None:
        (run / "eval.json").write_text(json.dumps(eval_json))
    return run


def test_method_names_follow_the_config():
    assert method_name({"model": {"type": "gbd", "text_encoder": {"type": "gru"}}}) == "GBD-GRU"
    assert method_name({"model": {"type": "gbd", "text_encoder": {"type": "bert"}}}) == "GBD-BERT"
    assert method_name({"model": {"type": "mssg"}}) == "MSSG"
    assert method_name({"model": {}, "provenance": {"init_from": "det/model"}}) == "MSSG+Pre"
    assert method_name({"model": {}, "provenance": {"init_from": "d"}, "data": {"load_image": True}}) == "MSSG+Pre+Img"
    image_only = {"init_from": "d", "init_only": ["image_branch"]}
    assert method_name({"model": {}, "provenance": image_only, "data": {"load_image": True}}) == "MSSG+Img"
    point_too = {"init_from": "d", "init_only": ["image_branch", "point_encoder"]}
    assert method_name({"model": {}, "provenance": point_too, "data": {"load_image": True}}) == "MSSG+Pre+Img"
    assert method_name({"model": {}, "data": {"paint_points": True}}) == "MSSG+Paint"
    assert method_name({"model": {"type": "detector"}}) is None


def test_table_rows_in_paper_order_with_last_eval_and_benchmark(tmp_path, capsys):
    runs = [
        _run(tmp_path, "pre", {"name": "mssg_pre_sim", "model": {"type": "mssg"}, "provenance": {"init_from": "x"}},
             [_eval_record(5, 3.0), _eval_record(10, 0.0)]),                  # last record: both correct
        _run(tmp_path, "mssg", {"name": "mssg_sim", "model": {"type": "mssg"}}, [_eval_record(10, 3.0)]),
        _run(tmp_path, "gru", {"name": "gbd_gru_sim", "model": {"type": "gbd", "text_encoder": {"type": "gru"}}},
             eval_json={k: v for k, v in _eval_record(0, 0.3).items() if k not in ("type", "step", "split")}),
        _run(tmp_path, "det", {"name": "detector_sim", "model": {"type": "detector"}}, [_eval_record(3, 9.0)]),
    ]
    bench = tmp_path / "bench.json"
    bench.write_text(json.dumps({"rows": [{"name": "mssg_sim", "ms_median": 40.0},
                                          {"name": "gbd_gru_sim", "ms_median": 80.0}],
                                 "ratios": {"mssg_over_gbd": 0.5}}))
    out = tmp_path / "table.md"
    assert main(["--runs", *map(str, runs), "--benchmark", str(bench), "--out", str(out)]) == 0
    lines = out.read_text().splitlines()
    body = [line for line in lines[2:] if line.startswith("| ")]
    assert [line.split("|")[1].strip() for line in body] == ["GBD-GRU", "MSSG", "MSSG+Pre"]
    cells = {line.split("|")[1].strip(): [c.strip() for c in line.split("|")[2:7]] for line in body}
    assert cells["MSSG+Pre"] == ["100.0", "100.0", "100.0", "100.0", "-"]
    assert cells["MSSG"] == ["50.0", "50.0", "50.0", "50.0", "40.0"]
    # 0.3 m along x on a 2 m wide car: BEV IoU 0.74 (> 0.5 and > 0.7), so GBD-GRU gets both right
    assert cells["GBD-GRU"] == ["100.0", "100.0", "100.0", "100.0", "80.0"]
    assert any("0.50" in line for line in lines)
    assert out.read_text() in capsys.readouterr().out


def test_run_without_evaluation_is_a_clear_error(tmp_path, capsys):
    run = _run(tmp_path, "empty", {"name": "mssg_sim", "model": {"type": "mssg"}})
    assert main(["--runs", str(run)]) == 2
    err = capsys.readouterr().err  # training.cli: one line "error: ..." on stderr
    assert "error: " in err and "no evaluation" in err
    assert main(["--runs", str(tmp_path / "missing")]) == 2


def test_detector_table_reads_detection_json_and_flags_image_and_augmentation(tmp_path, capsys):
    def det_run(folder, image, augment, mean_ap, nds):
        run = tmp_path / folder
        run.mkdir()
        model = {"type": "detector", **({"image_encoder": {"type": "resnet"}} if image else {})}
        data = {"augment": {"scale_range": [0.95, 1.05]} if augment else None}
        (run / "config.json").write_text(json.dumps({"model": model, "data": data}))
        (run / "detection.json").write_text(json.dumps({"mean_ap": mean_ap, "nd_score": nds, "num_samples": 95}))
        return run

    runs = [det_run("img_aug", True, True, 0.41, 0.52), det_run("plain", False, False, 0.30, 0.40)]
    assert main(["--detectors", *map(str, runs), "--out", str(tmp_path / "t4.md")]) == 0
    lines = [l for l in (tmp_path / "t4.md").read_text().splitlines() if l.startswith("| ") and "`" in l]
    cells = [[c.strip() for c in l.strip("|").split("|")] for l in lines]
    assert [c[:4] for c in cells] == [["", "", "30.0", "40.0"], ["✓", "✓", "41.0", "52.0"]]
    assert "95 val keyframes" in capsys.readouterr().out
    mssg = _run(tmp_path, "mssg", {"model": {"type": "mssg"}}, [_eval_record(5, 0.0)])
    assert main(["--detectors", str(mssg)]) == 2  # not a detector run
    (runs[1] / "detection.json").unlink()
    assert main(["--detectors", str(runs[1])]) == 2


def test_eval_name_reads_a_held_out_result_and_tag_adds_its_column(tmp_path, capsys):
    anns = [{"command_token": t, "category": "car", "center": [0.0, 10.0 * i, 0.0], "size": [2.0, 4.0, 1.5],
             "yaw": 0.0, "tags": tags} for i, (t, tags) in enumerate((("a", ["class", "color"]), ("b", ["class"])))]
    wrong_a = [{**anns[0], "center": [3.0, 0.0, 0.0]}, dict(anns[1])]   # misses the colour command only
    run = _run(tmp_path, "img", {"name": "mssg_img_sim", "model": {"type": "mssg"}, "data": {"load_image": True}},
               [_eval_record(10, 0.0)])                                   # the training eval: all correct
    (run / "heldout.json").write_text(json.dumps(evaluate_predictions(wrong_a, anns)))
    assert main(["--runs", str(run), "--eval", "heldout.json", "--tag", "color", "side"]) == 0
    out = capsys.readouterr().out
    header, _, row = out.splitlines()[:3]
    assert "BEV AP@A `color`" in header and "BEV AP@A `side`" in header
    cells = [c.strip() for c in row.split("|")[1:-1]]
    assert cells[:2] == ["MSSG+Img", "50.0"] and cells[6:8] == ["0.0 (1)", "-"]
    assert main(["--runs", str(run), "--eval", "nowhere.json"]) == 2
