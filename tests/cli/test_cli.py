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
                 "--no-calibrate"]) == 0
    meta = json.loads(capsys.readouterr().out)
    assert meta["training"]["iterations"] == 30 and (out / "cloud.ply").is_file()
    assert main(["render", str(out), "--transforms", str(tiny_class / "transforms.json"),
                 "--size", "32", "--out", str(tmp_path / "renders")]) == 0
    assert len(list((tmp_path / "renders").glob("*.png"))) == 105
