"""
RL Zoo's plot scripts in the documented install (the ``plots`` extra): ``rl_zoo3.plots.all_plots``, ``plot_from_file``
(with rliable's interval estimates, ``-r``, and its IQM curves, ``-iqm``) and ``plot_train`` run on a tiny ``sac_t4``
run and write their figures. All three import ``rliable.library``, which needs an ``arch`` that imports with the
installed pandas (``setup.cfg``).

``all_plots`` and ``plot_train`` only show their figures; they run here under a driver that selects matplotlib's Agg
backend and saves every open figure where ``plt.show()`` would display them.
"""

from __future__ import annotations

import pickle
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import zoo_env

pytest.importorskip("rl_zoo3")
pytest.importorskip("matplotlib")

TIMEOUT = 300
SHOW_SAVES = """
import sys
import matplotlib

matplotlib.use("Agg")
from matplotlib import pyplot as plt

prefix = sys.argv[1]


def show(*args, **kwargs):
    for number in plt.get_fignums():
        plt.figure(number).savefig(f"{prefix}_{number}.png")


plt.show = show
module, sys.argv = sys.argv[2], [sys.argv[2], *sys.argv[3:]]
import importlib
getattr(importlib.import_module(module), module.rsplit(".", 1)[1])()
"""


def python(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    result = subprocess.run(
        [sys.executable, *args], cwd=cwd, env=zoo_env(MPLBACKEND="Agg"), capture_output=True, text=True, timeout=TIMEOUT
    )
    assert result.returncode == 0, f"python {' '.join(args)}:\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}"
    return result


def test_rliable_library_imports_and_estimates():
    import numpy as np
    from rliable import library, metrics

    points, intervals = library.get_interval_estimates({"a": np.arange(6.0).reshape(3, 2)}, metrics.aggregate_iqm, reps=50)
    assert points["a"] == pytest.approx(2.5) and intervals["a"].shape == (2, 1)


def test_zoo_plot_scripts_on_a_tiny_sac_t4_run(tmp_path):
    for seed in ("0", "1"):  # two runs of two evaluation episodes: all_plots averages over both axes
        python(
            "-m",
            "rl_zoo3.train",
            "--algo",
            "sac_t4",
            "--env",
            "Pendulum-v1",
            "-n",
            "300",
            "--eval-freq",
            "100",
            "--eval-episodes",
            "2",
            "--seed",
            seed,
            "-f",
            "logs",
            "-params",
            "learning_starts:250",
            "policy_kwargs:dict(net_arch=[16])",
            cwd=tmp_path,
        )
    assert (tmp_path / "logs" / "sac_t4" / "Pendulum-v1_2" / "evaluations.npz").is_file()

    driver = tmp_path / "show_saves.py"
    driver.write_text(SHOW_SAVES)
    python(
        str(driver),
        "all_plots",
        "rl_zoo3.plots.all_plots",
        "-a",
        "sac_t4",
        "-e",
        "Pendulum-v1",
        "-f",
        "logs/",
        "-o",
        "results",
        "--no-million",
        cwd=tmp_path,
    )
    assert list(tmp_path.glob("all_plots_*.png"))
    with open(tmp_path / "results.pkl", "rb") as file:
        results = pickle.load(file)
    assert "Pendulum-v1" in results and any("sac_t4" in key.lower() for key in results["Pendulum-v1"])

    python(
        "-m",
        "rl_zoo3.plots.plot_from_file",
        "-i",
        "results.pkl",
        "-r",
        "-iqm",
        "-o",
        "from_file.png",
        "--format",
        "png",
        cwd=tmp_path,
    )
    assert (tmp_path / "from_file.png").stat().st_size > 0

    python(
        str(driver),
        "plot_train",
        "rl_zoo3.plots.plot_train",
        "-a",
        "sac_t4",
        "-e",
        "Pendulum-v1",
        "-f",
        "logs/",
        "-w",
        "1",
        cwd=tmp_path,
    )
    assert list(tmp_path.glob("plot_train_*.png"))
