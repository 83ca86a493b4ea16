"""What a new user of the CLIs hits: bad --device, --figures with any matplotlib, progress lines, --config files,
and the simulation's physics carried from mvreg.simulate to mvreg.register."""

import io
import json
import warnings
from pathlib import Path

import pytest
import torch

from mvreg import _cli
from mvreg import evaluate as E
from mvreg import register as R
from mvreg import simulate as S
from mvreg.evaluate import cli as evaluate_cli
from tests._extras import require


@pytest.fixture(scope="module")
def sim24(tmp_path_factory):
    """mvreg.simulate's output for two 24² views of the 24³ phantom."""
    out = tmp_path_factory.mktemp("sim24")
    assert S.main(["--out", str(out), "--size", "24", "--phantom-shape", "24", "--seed", "3", "--clean"]) == 0
    return out


def _register_args(sim, out, *extra):
    return [
        "--images", str(sim / "view0.npy"), str(sim / "view1.npy"), "--detector", str(sim / "detector.json"),
        "--init-poses", str(sim / "truth.json"), "--phantom-shape", "24", "--device", "cpu",
        "--out", str(out), *extra,
    ]  # fmt: skip


# --- --device -------------------------------------------------------------------------------------------


@pytest.mark.parametrize("bad", ["gpu", "cuda:x", "tpu", ""])
def test_parse_device_rejects_bad_names(bad):
    with pytest.raises(ValueError, match="--device must be 'auto', 'cpu', 'cuda' or 'cuda:K'"):
        _cli.parse_device(bad)
    assert _cli.parse_device("cpu") == torch.device("cpu")
    assert _cli.parse_device("auto").type in ("cpu", "cuda")


def test_bad_device_is_a_clear_error_in_every_cli(sim24, tmp_path, capsys):
    assert R.main(_register_args(sim24, tmp_path / "r.json", "--device", "gpu")) == 2
    assert "--device must be 'auto', 'cpu', 'cuda' or 'cuda:K', got 'gpu'" in capsys.readouterr().err
    assert E.main(["--init-noise", "1,5", "--device", "gpu", "--out", str(tmp_path / "ev")]) == 2
    assert "--device must be" in capsys.readouterr().err
    assert S.main(["--out", str(tmp_path / "s"), "--device", "gpu"]) == 2
    assert "--device must be" in capsys.readouterr().err


# --- --figures: matplotlib before and after boxplot's labels= → tick_labels= ------------------------------


class _FakeFig:
    def tight_layout(self):
        pass

    def savefig(self, path, dpi=None):
        Path(path).write_bytes(b"png")


class _FakeAxes:
    def __init__(self, keyword):
        self.keyword, self.got = keyword, None

    def set_yscale(self, *a, **k):
        pass

    def axhline(self, *a, **k):
        pass

    def set_ylabel(self, *a, **k):
        pass


def _fake_plt(keyword):
    """A pyplot whose Axes.boxplot takes only ``keyword`` for the tick labels (as matplotlib < 3.9 / ≥ 3.9)."""
    ax = _FakeAxes(keyword)
    if keyword == "tick_labels":

        def boxplot(data, *, tick_labels=None, showfliers=True):
            ax.got = tick_labels
    else:

        def boxplot(data, *, labels=None, showfliers=True):
            ax.got = labels

    ax.boxplot = boxplot

    class Plt:
        def subplots(self, figsize=None):
            return _FakeFig(), ax

        def close(self, fig):
            pass

    return Plt(), ax


_SUMMARY = {"methods": ["m"], "stages": ["initial", "fine"]}
_RECORDS = [
    {"method": "m", "stage": s, "counted": True, "mtre_3d_mm": v}
    for s, v in (("initial", 3.0), ("fine", 0.5), ("fine", 0.4))
]


@pytest.mark.parametrize("keyword", ["tick_labels", "labels"])
def test_boxplot_figure_with_old_and_new_matplotlib(keyword, tmp_path, monkeypatch):
    import mvreg.viz

    plt, ax = _fake_plt(keyword)
    monkeypatch.setattr(mvreg.viz, "require_matplotlib", lambda: plt)
    evaluate_cli._figures(tmp_path, _SUMMARY, _RECORDS)
    assert ax.got == ["m\ninitial", "m\nfine"] and (tmp_path / "mtre_boxplot.png").is_file()


@pytest.mark.extras
def test_boxplot_figure_with_installed_matplotlib(tmp_path):
    require("matplotlib")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a deprecated keyword fails too
        evaluate_cli._figures(tmp_path, _SUMMARY, _RECORDS)
    assert (tmp_path / "mtre_boxplot.png").stat().st_size > 1000


# --- progress lines -------------------------------------------------------------------------------------


class _Tty(io.StringIO):
    def isatty(self):
        return True


def test_progress_lines_only_on_a_terminal():
    tty, pipe = _Tty(), io.StringIO()
    for stream in (tty, pipe):
        p = _cli.Progress("mvreg.x", stream=stream, every_s=0.0)
        p.label = "pairs 1-2 of 2"
        for i in range(1, 4):
            p(i, 3, torch.tensor([[0.5, 0.7]]))
    lines = tty.getvalue().splitlines()
    assert len(lines) == 3 and lines[-1].startswith("[mvreg.x] pairs 1-2 of 2: iteration 3/3")
    assert "similarity mean 0.6000, min 0.5000" in lines[-1]
    assert pipe.getvalue() == ""
    forced = io.StringIO()
    _cli.Progress("mvreg.x", "on", stream=forced, every_s=1e9)(1, 5)  # the first line always comes
    assert forced.getvalue().count("\n") == 1
    with pytest.raises(ValueError, match="--progress"):
        _cli.Progress("mvreg.x", "sometimes")


def test_register_and_evaluate_report_progress(sim24, tmp_path, capsys):
    args = _register_args(sim24, tmp_path / "r.json", "--iterations", "3")
    assert R.main([*args, "--progress", "on"]) in (0, 1, 3)
    assert "[mvreg.register] iteration 3/3" in capsys.readouterr().err
    assert R.main(args) in (0, 1, 3)  # auto: captured output is not a terminal
    assert "iteration" not in capsys.readouterr().err
    ev = ["--init-noise", "1,5", "--pairs", "1", "--size", "24", "--phantom-shape", "24", "--preset", "paper", "--iterations", "2",
          "--device", "cpu", "--out", str(tmp_path / "ev")]  # fmt: skip
    assert E.main([*ev, "--progress", "on"]) == 0
    err = capsys.readouterr().err
    assert "[mvreg.evaluate] pairs 1-1 of 1: iteration 2/2" in err and "CT1 perturbed truth" in err


# --- --config -------------------------------------------------------------------------------------------


def test_register_config_file_and_precedence(sim24, tmp_path, capsys):
    cfg = tmp_path / "reg.toml"
    cfg.write_text(
        "[register]\n"
        f'images = ["{sim24 / "view0.npy"}", "{sim24 / "view1.npy"}"]\n'
        f'detector = "{sim24 / "detector.json"}"\n'
        f'init_poses = "{sim24 / "truth.json"}"\n'
        "phantom-shape = 24\niterations = 4\nlevels = [2, 1]\n"
        'device = "cpu"\nno_log = true\n'
        # a table of registration settings is --set: [register.local] return_best = false, ...
        "[register.local]\nreturn_best = false\n[register.local.optimizer]\nlr_rot = 0.002\n"
    )
    out = tmp_path / "r.json"
    assert R.main(["--config", str(cfg), "--iterations", "2", "--out", str(out)]) in (0, 1, 3)
    doc = json.loads(out.read_text())
    c = doc["config"]["local"]
    assert c["iterations"] == 2 and c["optimizer"]["lr_rot"] == 0.002  # the command line wins
    assert [lv["factor"] for lv in c["levels"]] == [2, 1]
    assert c["return_best"] is False and len(doc["trajectory"]["similarity"]) == 2
    # --set wins over the file's table
    assert R.main(["--config", str(cfg), "--iterations", "2", "--set", "local.optimizer.lr_rot=0.003",
                   "--out", str(out)]) in (0, 1)  # fmt: skip
    assert json.loads(out.read_text())["config"]["local"]["optimizer"]["lr_rot"] == 0.003
    # a flag on the command line wins over the file's table too
    table = tmp_path / "table.toml"
    table.write_text(cfg.read_text().replace("return_best = false", "return_best = false\niterations = 5"))
    assert R.main(["--config", str(table), "--iterations", "2", "--out", str(out)]) in (0, 1, 3)
    assert json.loads(out.read_text())["config"]["local"]["iterations"] == 2
    bad = tmp_path / "bad.toml"
    bad.write_text("[register.local]\nrate = 3\n")
    assert R.main(["--config", str(bad)]) == 2
    assert "unknown key 'rate'; valid keys here: iterations" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    bad.write_text("iterationz = 3\n")
    assert R.main(["--config", str(bad)]) == 2
    assert "has no option 'iterationz'" in capsys.readouterr().err
    bad.write_text("no_log = 3\n")
    assert R.main(["--config", str(bad)]) == 2
    assert "is a flag" in capsys.readouterr().err
    assert R.main(["--config", str(tmp_path / "none.toml")]) == 2
    assert "not found" in capsys.readouterr().err


def test_evaluate_config_file(tmp_path):
    cfg = tmp_path / "ev.json"
    out = tmp_path / "ev"
    cfg.write_text(json.dumps({
        "init_noise": "1,5", "pairs": 1, "size": 24, "phantom_shape": 24, "iterations": 3, "device": "cpu",
        "out": str(out),
    }))  # fmt: skip
    assert E.main(["--config", str(cfg)]) == 0
    doc = json.loads((out / "results.json").read_text())
    assert doc["pairs"] == 1 and doc["register"]["local"]["iterations"] == 3


# --- the simulation's physics ---------------------------------------------------------------------------


def test_simulate_records_physics_and_register_uses_it(sim24, tmp_path):
    truth = json.loads((sim24 / "truth.json").read_text())
    assert truth["physics"]["intensity"] == "mu" and truth["physics"]["bone_multiplier"] == 1.0
    out = tmp_path / "r.json"
    assert R.main(_register_args(sim24, out, "--preset", "paper", "--iterations", "1")) in (0, 1, 3)
    c = json.loads(out.read_text())["config"]["drr"]
    assert (c["intensity"], c["bone_multiplier"]) == ("mu", 1.0)
    # given options win over the record
    assert R.main(_register_args(sim24, out, "--preset", "paper", "--iterations", "1", "--bone-multiplier", "2")) in (0, 1, 3)
    c = json.loads(out.read_text())["config"]["drr"]
    assert (c["intensity"], c["bone_multiplier"]) == ("mu", 2.0)
    # poses without a physics record: the paper's DRRs (DiffDRR density, bone x 2.5)
    bare = tmp_path / "bare.json"
    bare.write_text(json.dumps({"T_world_from_cam": truth["T_world_from_cam"]}))
    args = _register_args(sim24, out, "--preset", "paper", "--iterations", "1")
    args[args.index("--init-poses") + 1] = str(bare)
    assert R.main(args) in (0, 1, 3)
    c = json.loads(out.read_text())["config"]["drr"]
    assert (c["intensity"], c["bone_multiplier"]) == ("diffdrr", 2.5)
    broken = tmp_path / "broken.json"
    broken.write_text(json.dumps({"T_world_from_cam": truth["T_world_from_cam"], "physics": {"intensity": "x"}}))
    args[args.index("--init-poses") + 1] = str(broken)
    assert R.main(args) == 2


def test_evaluate_writes_its_tables_under_an_ascii_locale(tmp_path):
    """tables.md holds ± and —: it must be written as UTF-8 whatever the locale (a C locale's codec is ASCII)."""
    import os
    import subprocess
    import sys

    env = {**os.environ, "LC_ALL": "C", "LANG": "C", "PYTHONUTF8": "0", "PYTHONCOERCECLOCALE": "0",
           "PYTHONPATH": str(Path(__file__).resolve().parents[2])}  # fmt: skip
    out = tmp_path / "ev"
    cmd = [sys.executable, "-m", "mvreg.evaluate", "--init-noise", "1,5", "--pairs", "1", "--size", "16",
           "--phantom-shape", "16", "--preset", "paper", "--iterations", "1", "--device", "cpu", "--out", str(out)]  # fmt: skip
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, encoding="utf-8", errors="replace")
    assert proc.returncode == 0, proc.stderr
    assert "±" in (out / "tables.md").read_text(encoding="utf-8")


def test_help_says_each_default_once_and_none_for_required_options():
    import re

    from mvreg.train import cli as TC

    for parser in (TC.build_parser(), R.build_parser(), E.build_parser(), S.build_parser()):
        text = re.sub(r"\s+", " ", parser.format_help())
        assert "(default: None)" not in text, parser.prog
        for action in parser._actions:
            if not action.option_strings or not action.help:
                continue
            help_text = parser._get_formatter()._expand_help(action)
            assert help_text.lower().count("default") <= 1, (parser.prog, action.option_strings, help_text)
            if action.required:
                assert "default" not in help_text.lower(), (parser.prog, action.option_strings)
    out = re.sub(r"\s+", " ", S.build_parser().format_help())
    assert "(default: 2)" in out  # --views: a real default, said once


def test_small_things_a_new_user_trips_on(tmp_path, capsys, monkeypatch):
    import runpy
    import sys

    import nibabel as nib
    import numpy as np

    from mvreg.data import load_ct
    from mvreg.preprocess import check_image, load_image
    from mvreg.train import cli as TC

    bad = tmp_path / "view0.npy"
    bad.write_bytes(b"\x93NUMPY garbage, not an array")
    with pytest.raises(ValueError, match="not a valid NumPy array") as exc:
        load_image(bad)
    assert "pickle" not in str(exc.value)
    flat = tmp_path / "flat.npy"
    np.save(flat, np.full((8, 8), 7.0, np.float32))
    with pytest.raises(ValueError, match=r"image .*flat\.npy is constant \(7\)"):
        load_image(flat)
    x = torch.rand(2, 2, 1, 8, 8)
    x[1, 0] = 3.0
    with pytest.raises(ValueError, match=r"X-ray \(1, 0, 0\) of \(2, 2, 1\) is constant"):
        check_image(x, "X-ray")
    # a CT in mu (1/mm) instead of HU loads, with a warning
    mu = np.zeros((8, 8, 8), np.float32)
    mu[2:6, 2:6, 2:6] = 0.02
    nib.save(nib.Nifti1Image(mu, np.eye(4)), str(tmp_path / "mu.nii.gz"))
    capsys.readouterr()
    load_ct(tmp_path / "mu.nii.gz")
    assert "does not look like HU" in capsys.readouterr().err
    hu = np.where(mu > 0, 400.0, -1000.0).astype(np.float32)
    nib.save(nib.Nifti1Image(hu, np.eye(4)), str(tmp_path / "hu.nii.gz"))
    load_ct(tmp_path / "hu.nii.gz")
    assert "HU" not in capsys.readouterr().err
    # python -m mvreg says what it starts
    monkeypatch.setattr(TC, "main", lambda argv=None: 0)
    monkeypatch.setattr(sys, "argv", ["mvreg"])
    with pytest.raises(SystemExit) as done:
        runpy.run_module("mvreg", run_name="__main__")
    assert done.value.code == 0
    err = capsys.readouterr().err
    assert "python -m mvreg is python -m mvreg.train" in err and "800 steps" in err and "--help" in err
