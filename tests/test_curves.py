"""``python -m bvcf.curves``: validation success against training steps, from the runs' TensorBoard logs."""

import csv
import json

import pytest
from torch.utils.tensorboard import SummaryWriter

from bvcf.curves import CurvesConfig, flatness, main


def _run(folder, points, resumed=(), finished=True):
    for part in (points, resumed):
        if part:
            writer = SummaryWriter(str(folder / "tb"))
            for step, rate in part:
                writer.add_scalar("eval/success_rate", rate, step)
                writer.add_scalar("train/loss", 1.0 / (1 + step), step)
            writer.close()
    (folder / "result.json").write_text(json.dumps(dict(finished=finished)))
    return folder


def test_the_curves_of_two_runs_are_read_written_and_judged_flat_or_not(tmp_path):
    rising = _run(tmp_path / "rising", [(100, 0.1), (200, 0.3), (300, 0.5)], resumed=[(300, 0.6), (400, 0.8)])
    flat = _run(tmp_path / "flat", [(100, 0.5), (200, 0.7), (300, 0.72), (400, 0.74), (500, 0.76)])
    stopped = _run(tmp_path / "stopped", [(100, 0.5), (200, 0.52)], finished=False)
    curves = main(CurvesConfig(runs=(rising, flat, stopped), out=tmp_path / "out"))
    # a step logged again by a resumed run keeps its last value
    assert curves[0]["points"] == [(100, pytest.approx(0.1)), (200, pytest.approx(0.3)), (300, pytest.approx(0.6)),
                                   (400, pytest.approx(0.8))]
    with open(tmp_path / "out" / "curves.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 11 and rows[0]["method"] == "rising" and float(rows[8]["success_rate"]) == pytest.approx(0.76)
    readme = (tmp_path / "out" / "README.md").read_text()
    assert "| rising | rising | ? | 4 | 60 -> 80 | not flat (+20 points over the last 100 steps) |" in readme
    assert "| flat | flat | ? | 5 | 74 -> 76 | flat |" in readme
    # a run stopped before its budget's end is not called converged by its last two points alone
    assert "| stopped | stopped | ? | 2 | 50 -> 52 | training not finished; flat |" in readme
    assert (tmp_path / "out" / "curves.png").stat().st_size > 10_000


def test_a_curve_needs_two_points_to_be_judged_and_a_run_needs_its_log():
    assert flatness([(1, 0.5)], 0.05) == "too few points"
    assert flatness([(1, 0.5), (2, 0.56)], 0.05) == "not flat (+6 points over the last 1 step)"
    assert flatness([(1000, 0.5), (2300, 0.4)], 0.05) == "not flat (-10 points over the last 1,300 steps)"
    with pytest.raises(FileNotFoundError, match="--eval-every"):
        main(CurvesConfig(runs=("/nonexistent-run",)))


def test_keep_adds_a_run_to_the_curves_already_written_whose_folders_are_gone(tmp_path):
    import shutil

    old = _run(tmp_path / "old", [(100, 0.2), (200, 0.4)])
    again = _run(tmp_path / "again", [(100, 0.1)])
    main(CurvesConfig(runs=(old, again), out=tmp_path / "out"))
    shutil.rmtree(old)
    _run(again, [(200, 0.9)])
    new = _run(tmp_path / "new", [(50, 0.5)])
    curves = main(CurvesConfig(runs=(again, new), out=tmp_path / "out", keep=True))
    assert [(c["run"], c["points"]) for c in curves] == [
        (str(old), [(100, pytest.approx(0.2)), (200, pytest.approx(0.4))]),
        (str(again), [(100, pytest.approx(0.1)), (200, pytest.approx(0.9))]),
        (str(new), [(50, pytest.approx(0.5))])]
    assert f"keeping the curves of {old} from an earlier command" in (tmp_path / "out" / "README.md").read_text()
    # without --keep the folders given are all there is
    assert len(main(CurvesConfig(runs=(new,), out=tmp_path / "out"))) == 1
