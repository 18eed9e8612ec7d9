"""benchmarks/perception_eval.py: its table from hand-made reports and its CLI's error lines."""

import pytest

from benchmarks import perception_eval


def _det(car_ap, by, ped):
    return {"map": round((car_ap + ped) / 2, 4),
            "per_class": {"car": {"ap": car_ap, "ap_by_threshold": by}, "pedestrian": {"ap": ped},
                          "truck": {"ap": 0.1}}}


def test_table_rows_read_the_observed_car_ap_and_both_detection_figures():
    row = {"checkpoint": "a/stage1", "split": "val", "detection": _det(0.25, [0.06, 0.13, 0.3, 0.51], 0.08),
           "detection_observed": _det(0.29, [0.07, 0.17, 0.36, 0.57], 0.12), "map": {"map": 0.25}}
    md = perception_eval.table([row, {**row, "split": "test"}]).splitlines()
    assert len(md) == 4
    assert md[2] == ("| a/stage1 | val | 0.165 / 0.205 | 0.290 (0.07 / 0.17 / 0.36 / 0.57) | 0.080 / 0.120 "
                     "| 0.100 | 0.250 | - | - | - | - |")
    vel = {"mave": 2.345, "moving_gt_speed": 5.123, "moving_pred_speed": 0.4,
           "per_class": {"car": {"ave": 1.926, "matches": 4000}, "bus": {"ave": 8.0, "matches": 3}}}
    assert perception_eval.table([{**row, "velocity": vel}]).splitlines()[2].endswith(
        "| 2.35 | 1.93 | 0.40 / 5.12 | - |")
    split = {**vel, "carried": {"moving_matches": 30, "moving_pred_speed": 0.16, "moving_gt_speed": 3.16},
             "new": {"moving_matches": 332, "moving_pred_speed": 1.19, "moving_gt_speed": 3.6}}
    assert perception_eval.table([{**row, "velocity": split}]).splitlines()[2].endswith(
        "| 0.40 / 5.12 | 30 / 332 (0.16 / 3.16) |")
    no_car = {**vel, "per_class": {"pedestrian": {"ave": 0.1, "matches": 9}}}
    assert perception_eval.table([{**row, "velocity": no_car}]).splitlines()[2].endswith(
        "| 2.35 | - | 0.40 / 5.12 | - |")
    nus = {k: v for k, v in row.items() if k != "detection_observed"}
    assert "| 0.165 |" in perception_eval.table([nus]).splitlines()[2]  # no observed figure: all boxes


def test_cli_refuses_a_missing_checkpoint_and_an_unknown_split(tmp_path, capsys):
    assert perception_eval.main(["--checkpoint", str(tmp_path / "nope")]) == 2
    assert "no checkpoint at" in capsys.readouterr().err
    (tmp_path / "model.safetensors").write_bytes(b"")
    assert perception_eval.main(["--checkpoint", str(tmp_path), "--split", "valid"]) == 2
    assert "unknown split 'valid'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        perception_eval.main(["--help"])
