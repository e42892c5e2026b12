"""`swishbench train` bakes when the bake is missing, writes the model, prints figures; `eval` reads them back."""

import json

from conftest import TINY
from test_cli_bake import swishbench


def test_train_bakes_first_then_eval(tmp_path):
    result = swishbench("train", TINY, "--out", tmp_path, "--json", tmp_path / "r.json")
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "default_body.h5").exists() and (tmp_path / "default_body.model.h5").exists()
    assert "VQ ratio vs BC5" in result.stdout and "vertex RMSE, SwishNet" in result.stdout
    report = json.loads((tmp_path / "r.json").read_text())[0]
    assert report["vq"]["bytes_compressed"] > 0 and report["test"]["test_poses"] > 0
    again = swishbench("train", TINY, "--out", tmp_path)
    assert again.returncode == 0 and json.loads((tmp_path / "r.json").read_text())[0]["bake"] == report["bake"]
    ev = swishbench("eval", tmp_path / "default_body.model.h5", tmp_path / "default_body.h5")
    assert ev.returncode == 0, ev.stderr
    assert f"{report['test']['network']['rmse_mm']:.3f}" in ev.stdout
    bad = swishbench("eval", tmp_path / "default_body.h5", tmp_path / "default_body.h5")
    assert bad.returncode == 2 and "not a swishbench model file" in bad.stderr
