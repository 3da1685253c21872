import json

import pytest

from cli.main import COMMANDS, main
from core.evaluation.bench_mad import markdown_table
from core.io.transforms import frame_stem


def test_frame_stem():
    assert frame_stem("./test/r_7") == "r_7"
    assert frame_stem("./test/r_7.png") == "r_7"
    assert frame_stem("train/good/12.PNG") == "12"


def test_every_command_has_help(capsys):
    for name in COMMANDS:
        with pytest.raises(SystemExit) as exc:
            main([name, "--help"])
        assert exc.value.code == 0
        assert "usage" in capsys.readouterr().out


def test_markdown_table_has_a_mean_row():
    row = {"class": "A", "image_auroc": 1.0, "pixel_auroc": 0.9, "aupro": 0.8,
           "seconds_per_image_median": 2.0, "train_seconds": 100.0,
           "baseline": {"image_auroc": 0.5, "pixel_auroc": 0.6, "aupro": 0.4}}
    mean = {k: row[k] for k in ("image_auroc", "pixel_auroc", "aupro", "seconds_per_image_median")}
    mean["baseline"] = row["baseline"]
    table = markdown_table([row], mean)
    assert "| A | 1.000 | 0.900 | 0.800 | 0.500 |" in table
    assert table.splitlines()[-1].startswith("| **mean** | 1.000")


def test_train_and_render_commands(tiny_class, tmp_path, capsys):
    out = tmp_path / "model"
    assert main(["train", str(tiny_class), "--out", str(out), "--size", "40",
                 "--iterations", "30", "--json", "--max-gaussians", "3000",
                 "--holdout-every", "7", "--no-calibrate"]) == 0
    meta = json.loads(capsys.readouterr().out)
    assert meta["training"]["iterations"] == 30 and (out / "cloud.ply").is_file()
    assert meta["training"]["holdout_views"] == 105 // 7
    assert main(["render", str(out), "--transforms", str(tiny_class / "transforms.json"),
                 "--size", "32", "--out", str(tmp_path / "renders")]) == 0
    assert len(list((tmp_path / "renders").glob("*.png"))) == 105
    assert main(["render", str(out), "--transforms", str(tiny_class / "transforms.json"),
                 "--out", str(tmp_path / "full")]) == 0  # at the model's own size
    import cv2

    assert cv2.imread(str(next((tmp_path / "full").glob("*.png")))).shape[:2] == (40, 40)


# --- a first time without rough edges: one readable line, exit code 2 ---------------------
def _error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err  # one line, no traceback
    return err[0]


@pytest.mark.parametrize("argv, names", [
    (["train", "DATA", "--out", "m", "--size", "-5"], "--size"),
    (["train", "DATA", "--out", "m", "--iterations", "0"], "--iterations"),
    (["synth", "OUT", "--classes", "0"], "--classes"),
    (["train", "no/such/folder", "--out", "m"], "no/such/folder"),
    (["detect", "MODEL", "IMAGE", "--overlay", "no/such/dir/o.png"], "no/such/dir"),
])
def test_bad_options_are_one_line(argv, names, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for placeholder in ("DATA", "MODEL", "IMAGE"):
        (tmp_path / placeholder).mkdir()
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    line = _error_line(capsys)
    assert line.startswith(f"splatpose {argv[0]}: error:") and names in line, line


def test_data_errors_are_one_line(tmp_path, capsys):
    truncated = tmp_path / "cut.png"
    truncated.write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 20)
    (tmp_path / "model").mkdir()
    assert main(["detect", str(tmp_path / "model"), str(truncated)]) == 2
    assert "model" in _error_line(capsys)
    cls = tmp_path / "cls"
    (cls / "train" / "good").mkdir(parents=True)
    (cls / "transforms.json").write_text(json.dumps({"not": "transforms"}))
    assert main(["train", str(cls), "--out", str(tmp_path / "m")]) == 2
    line = _error_line(capsys)
    assert "transforms.json" in line and "frames" in line


def test_version_and_help(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0 and capsys.readouterr().out.startswith("splatpose ")
    with pytest.raises(SystemExit):
        main(["--help"])
    out = capsys.readouterr().out
    assert "a first run" in out and "splatpose serve" in out


def test_dataset_command(tiny_class, tmp_path, capsys):
    assert main(["dataset", str(tiny_class), "--size", "20"]) == 0
    assert "mad layout" in capsys.readouterr().out
    assert main(["dataset", str(tmp_path)]) == 2
    assert "not a dataset folder" in _error_line(capsys)


def test_synth_writes_the_views_asked_for(tmp_path, capsys):
    args = [str(tmp_path), "--classes", "1", "--size", "24", "--train-views", "24",
            "--test-per-type", "1", "--seed", "3"]
    assert main(["synth", *args]) == 0
    assert "[1/1] 00Brickling" in capsys.readouterr().out
    assert len(list((tmp_path / "00Brickling" / "train" / "good").glob("*.png"))) == 24
    assert main(["synth", *args]) == 2  # refuses to overwrite without --overwrite
    assert "exists" in _error_line(capsys)


def test_demo_self_check_fails_on_a_wrong_verdict():
    from cli.commands.demo import verdict_check

    ok, lines = verdict_check([("good.png", "normal", "normal"),
                               ("Missing.png", "anomalous", "anomalous")])
    assert ok and "right" in lines[-1]
    ok, lines = verdict_check([("good.png", "normal", "normal"),
                               ("Missing.png", "anomalous", "normal")])  # threshold too high
    assert not ok and any("WRONG: Missing.png" in line for line in lines)


def test_bench_store_keeps_the_memory_bound(tiny_model, tiny_class, capsys):
    image = next((tiny_class / "test" / "good").glob("*.png"))
    assert main(["bench", "store", "--model-dir", str(tiny_model), "--image", str(image),
                 "--products", "5", "--max-loaded", "2", "--detections", "3"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["products"] == 5 and out["loaded_at_end"] == 2
    assert out["evictions"] >= 3 and out["load_s_median"] > 0
    assert out["detections_per_s_per_core"] > 0 and out["tensor_mb_per_model"] > 0


def test_calibrate_refuses_a_good_folder_without_images(tiny_model, tmp_path):
    (tmp_path / "empty").mkdir()
    for flag in ("--good", "--add-good"):  # refused before any calibration runs
        with pytest.raises(SystemExit, match="no images"):
            main(["calibrate", str(tiny_model), flag, str(tmp_path / "empty")])


def test_calibrate_add_good_keeps_the_calibration_and_adds_the_photos(tiny_model, tiny_class,
                                                                     tmp_path, capsys):
    import shutil

    from core.anomaly import Detector
    from core.anomaly.calibrate import with_good_scores

    model = tmp_path / "m"
    shutil.copytree(tiny_model, model)
    before = json.loads((model / "model.json").read_text())["calibration"]
    good = tiny_class / "test" / "good"
    assert main(["calibrate", str(model), "--add-good", str(good)]) == 0
    det = Detector.load(model)
    cal = det.model.metadata["calibration"]
    assert cal["term_weights"] == before["term_weights"]  # not calibrated again
    assert cal["line_photos"] == len(list(good.glob("*.png")))
    assert cal["image_threshold"] == pytest.approx(
        with_good_scores(before, cal["line_scores"])["image_threshold"])
    err = capsys.readouterr().err
    assert "good line photos in the image threshold" in err
    assert len(cal["line_scores"]) < 20 and "add at least" in err  # the advice, until 20
    with pytest.raises(SystemExit):  # one or the other
        main(["calibrate", str(model), "--add-good", str(good), "--good", str(good)])


def test_calibrate_writes_the_field_the_thresholds_go_with(tiny_model, tmp_path, capsys):
    import shutil

    from core.anomaly import Detector
    from core.anomaly.detect import NORMAL_ERROR

    model = tmp_path / "m"
    shutil.copytree(tiny_model, model)
    (model / "extras" / f"{NORMAL_ERROR}.pt").unlink()  # lost: detection refuses the model
    assert main(["calibrate", str(model)]) == 0
    assert (model / "extras" / f"{NORMAL_ERROR}.pt").is_file()
    det = Detector.load(model)
    assert det.normal_error is not None
    assert det.normal_error.level == det.model.metadata["calibration"]["normal_error_level"]
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["image_threshold"] == pytest.approx(det.image_threshold)
