"""The shell scripts of scripts/ parse (``bash -n``): they run for hours, so a syntax error would surface late. And
ship_models.py picks the weights it is asked for."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPTS = sorted((Path(__file__).resolve().parent.parent / "scripts").glob("*.sh"))


def test_there_are_scripts():
    assert any(p.name == "finetune_models.sh" for p in SCRIPTS)


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: p.name)
def test_script_parses(script):
    result = subprocess.run(["bash", "-n", str(script)], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr


def _fake_run(runs: Path, name: str, validation_1pe: dict[int, float]) -> None:
    """A finished training run as ship_models.py reads it: settings, per-epoch validation and two weights files."""
    run = runs / name
    run.mkdir(parents=True)
    settings = {"representation": name.split("_")[0], "fusion": name.split("_")[1], "init_checkpoint": ""}
    (run / "config.json").write_text(json.dumps({"config": settings, "train_data": ["d/seed100000"],
                                                 "val_data": ["d/seed100100"], "train_frames": 8,
                                                 "val_frames": 2}))
    epochs = [{"epoch": e, "validation": {"1PE": v}, "seconds": 1.0} for e, v in validation_1pe.items()]
    (run / "summary.json").write_text(json.dumps({"epochs": epochs}))
    (run / "best.pth").write_bytes(b"best")
    (run / "final.pth").write_bytes(b"final")


def test_ship_models_ships_the_best_validation_epoch_or_with_final_the_last(tmp_path):
    script = Path(__file__).resolve().parent.parent / "scripts" / "ship_models.py"
    runs, target = tmp_path / "runs", tmp_path / "models"
    _fake_run(runs, "mdes_bth", {0: 40.0, 1: 30.0, 2: 33.0})
    ship = lambda *extra: subprocess.run([sys.executable, str(script), str(runs), str(target), *extra],  # noqa: E731
                                         capture_output=True, text=True, check=True).stdout
    ship()
    entry = json.loads((target / "provenance.json").read_text())["models"]["mdes_bth"]
    assert (target / "mdes_bth.pth").read_bytes() == b"best"
    assert (entry["shipped_epoch"], entry["validation"]["1PE"], entry["selection"]) == (1, 30.0,
                                                                                        "lowest validation 1PE")
    # --merge keeps a shipped model whose validation is better (the run trained on: new weights, the same 1PE);
    # --final replaces it with the run's last epoch
    (runs / "mdes_bth" / "best.pth").write_bytes(b"best, trained on")
    assert "kept the shipped model" in ship("--merge")
    assert (target / "mdes_bth.pth").read_bytes() == b"best"
    ship("--merge", "--final", "--command", "again")
    entry = json.loads((target / "provenance.json").read_text())["models"]["mdes_bth"]
    assert (target / "mdes_bth.pth").read_bytes() == b"final"
    assert (entry["shipped_epoch"], entry["validation"]["1PE"], entry["selection"]) == (2, 33.0, "final epoch")
    assert entry["command"] == "again" and entry["replaced"]["shipped_epoch"] == 1


def test_ship_models_keeps_the_entry_of_weights_already_shipped(tmp_path):
    """Shipping an OUT again after one more of its runs finished leaves the others' provenance (their command)."""
    script = Path(__file__).resolve().parent.parent / "scripts" / "ship_models.py"
    runs, target = tmp_path / "runs", tmp_path / "models"
    ship = lambda *extra: subprocess.run([sys.executable, str(script), str(runs), str(target), *extra],  # noqa: E731
                                         capture_output=True, text=True, check=True).stdout
    _fake_run(runs, "mdes_bth", {0: 40.0, 1: 30.0})
    ship("--merge", "--final", "--command", "first")
    _fake_run(runs, "mdes_vsh", {0: 40.0, 1: 28.0})
    out = ship("--merge", "--final", "--command", "second")
    models = json.loads((target / "provenance.json").read_text())["models"]
    assert "mdes_bth: already shipped, entry kept" in out
    assert (models["mdes_bth"]["command"], models["mdes_vsh"]["command"]) == ("first", "second")
    # new weights under a shipped name are shipped again, with the new command
    (runs / "mdes_bth" / "final.pth").write_bytes(b"final, trained on")
    ship("--merge", "--final", "--command", "third")
    models = json.loads((target / "provenance.json").read_text())["models"]
    assert (target / "mdes_bth.pth").read_bytes() == b"final, trained on"
    assert (models["mdes_bth"]["command"], models["mdes_vsh"]["command"]) == ("third", "second")
