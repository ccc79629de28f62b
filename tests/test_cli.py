import cv2
import numpy as np
import pytest
from PIL import Image

from training.cli import main


def test_simulate_writes_mp4_gif_and_png(tmp_path):
    mp4, gif, png = tmp_path / "ep.mp4", tmp_path / "ep.gif", tmp_path / "last.png"
    assert main(["simulate", "--seconds", "2", "--fps", "5", "--out", str(mp4), "--picture", str(png), "--quiet",
                 "--config", '{"traffic": {"warmup_s": 5.0}}']) == 0
    cap = cv2.VideoCapture(str(mp4))
    n = 0
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        n += 1
    assert n == 10 and frame is None
    assert cv2.imread(str(png)).shape[2] == 3
    assert main(["simulate", "--seconds", "1", "--fps", "4", "--random-layout", "--out", str(gif), "--quiet"]) == 0
    im = Image.open(gif)
    assert im.n_frames == 4 and np.asarray(im.convert("RGB")).ndim == 3
    # nothing half-written is left beside the outputs
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ep.gif", "ep.mp4", "last.png"]


def test_simulate_rejects_bad_config_and_paths(tmp_path, capsys):
    assert main(["simulate", "--config", '{"traffic": {"max_vehicle": 3}}', "--quiet"]) == 2
    assert "did you mean 'max_vehicles'" in capsys.readouterr().err
    assert main(["simulate", "--seconds", "1", "--out", str(tmp_path / "x.avi"), "--quiet"]) == 2
    assert not list(tmp_path.iterdir())


def test_train_help_names_every_training_preset(capsys):
    # the help is written by hand (the parser does not import the training config); keep it in step
    from training.config import TRAIN_PRESETS

    with pytest.raises(SystemExit):
        main(["train", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for name in TRAIN_PRESETS:
        assert name in text.split("training preset (")[1].split(")")[0], name
