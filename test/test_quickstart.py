"""training.quickstart's printed table: the language ablation line and the tag table."""
from training.metrics import evaluate_predictions
from training.quickstart import language_line, tag_markdown


def _result(hit_first_only: bool) -> dict:
    anns = [{"command_token": t, "category": "car", "center": [0.0, 10.0 * i, 0.0], "size": [2.0, 4.0, 1.5],
             "yaw": 0.0, "tags": ["class", "side"] if i else ["class"]} for i, t in enumerate("abcd")]
    preds = [dict(a) for a in anns]
    if hit_first_only:
        preds = [preds[0]] + [{**p, "center": [9.0, p["center"][1], 0.0]} for p in preds[1:]]
    return evaluate_predictions(preds, anns)


def test_language_line_reports_the_kept_share_of_bev_ap():
    plain, shuffled = _result(False), _result(True)
    assert plain["bev_ap"]["A"] == 100.0 and shuffled["bev_ap"]["A"] == 25.0
    assert language_line(plain, shuffled) == ("Language ablation: with shuffled commands BEV AP@A falls from 100.0 "
                                              "to 25.0 (25 % kept; the bar is <= 50 %).")
    rows = tag_markdown(shuffled).splitlines()
    assert rows[2].startswith("| class | 4 | 25.0") and rows[3].startswith("| side | 3 | 0.0")
