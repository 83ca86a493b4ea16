"""Reading a file a user is given runs no code: a checkpoint whose unpickling would create a file (a
``__reduce__`` payload) is refused by every command that reads checkpoints, with one line naming the file,
exit 2, and the file is never created; corrupt checkpoints keep their own message; an EPS file named ``.png``
is not rendered (Pillow would run Ghostscript on it); a YAML config's Python tags build nothing."""

import importlib.util
import sys
from pathlib import Path

import pytest
import torch

from mvreg import evaluate as E
from mvreg import register as R
from mvreg import simulate as S
from mvreg import train as T
from mvreg import training_config as C
from mvreg.files.checkpoints import load_checkpoint, load_training_state
from mvreg.preprocess import load_image
from tests.mvreg.conftest import TINY, tiny_train

ROOT = Path(__file__).resolve().parents[2]


class _CreatesAFile:
    """Unpickles to ``exec("open(path, 'w').close()")``: what a hostile checkpoint could do (or worse)."""

    def __init__(self, path: Path):
        self.path = str(path)

    def __reduce__(self):
        return (exec, (f"open({self.path!r}, 'w').close()",))


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A genuine 2-step run (``model.pt``, ``last.pt``) and two simulated views of its phantom."""
    root = tmp_path_factory.mktemp("safety")
    model = tiny_train(root / "run")
    sim = root / "sim"
    assert S.main(["--out", str(sim), "--size", "32", "--phantom-shape", "32", "--seed", "1", "--clean"]) == 0
    return {"model": model, "last": model.parent / "last.pt", "sim": sim}


def _hostile(genuine: Path, tmp_path: Path) -> tuple[Path, Path]:
    """``genuine``'s content plus one payload field, saved as ``tmp_path/<name>``; returns (it, the payload's
    file)."""
    marker = tmp_path / "payload-ran"
    state = torch.load(genuine, map_location="cpu", weights_only=True)
    bad = tmp_path / genuine.name
    torch.save({**state, "notes": _CreatesAFile(marker)}, bad)
    return bad, marker


def _pipeline():
    spec = importlib.util.spec_from_file_location("_bench_pipeline", ROOT / "benchmarks" / "pipeline.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def _pipeline_main(argv: list[str]) -> int:
    try:
        _pipeline().main(argv)
    except SystemExit as exc:
        return exc.code
    return 0


def _commands(bad: Path, sim: Path, out: Path) -> dict:
    """Each checkpoint-reading command, given ``bad``: ``name → the call`` (its exit status)."""
    views = [str(sim / "view0.npy"), str(sim / "view1.npy")]
    return {
        "mvreg.register": lambda: R.main(["--checkpoint", str(bad), "--images", *views, "--preset", "paper", "--iterations", "1",
                                          "--device", "cpu", "--out", str(out / "r.json")]),
        "mvreg.evaluate": lambda: E.main(["--cross", str(bad), "--pairs", "1", "--preset", "paper", "--iterations", "1",
                                          "--device", "cpu", "--out", str(out)]),
        "mvreg.simulate": lambda: S.main(["--checkpoint", str(bad), "--out", str(out)]),
        "mvreg.train --resume": lambda: T.main([*TINY, "--steps", "2", "--out", str(out),
                                                "--resume", str(bad)]),
        "benchmarks/pipeline.py": lambda: _pipeline_main(["--checkpoint", str(bad), "--pairs", "1",
                                                          "--device", "cpu", "--out", str(out),
                                                          "--preset", "paper", "--", "--iterations", "1"]),
    }  # fmt: skip


COMMANDS = ["mvreg.register", "mvreg.evaluate", "mvreg.simulate", "mvreg.train --resume",
            "benchmarks/pipeline.py"]


@pytest.mark.parametrize("command", COMMANDS)
def test_every_checkpoint_reader_refuses_a_payload_and_runs_none_of_it(command, trained, tmp_path, capsys):
    bad, marker = _hostile(trained["last" if command == "mvreg.train --resume" else "model"], tmp_path)
    out = tmp_path / "out"
    rc = _commands(bad, trained["sim"], out)[command]()
    err = capsys.readouterr().err
    assert not marker.exists(), f"{command} ran the checkpoint's payload"
    assert rc == 2
    errors = [line for line in err.splitlines() if "error:" in line]
    assert len(errors) == 1 and "Traceback" not in err, err
    assert f"refused to load checkpoint {bad}" in errors[0] and "exec" in errors[0]
    assert not (out / "r.json").exists() and not (out / "results.json").exists()
    assert not (out / "last.pt").exists()


def test_the_loaders_refuse_it_and_still_read_genuine_checkpoints(trained, tmp_path):
    bad, marker = _hostile(trained["model"], tmp_path)
    with pytest.raises(ValueError, match="refused to load checkpoint") as exc:
        load_checkpoint(bad, resolve=False)
    assert "\n" not in str(exc.value) and not marker.exists()
    marker.unlink(missing_ok=True)
    bad_last, marker = _hostile(trained["last"], tmp_path)
    with pytest.raises(ValueError, match="refused to load checkpoint"):
        load_training_state(bad_last)
    assert not marker.exists()
    # what mvreg.train writes loads as data only: the model, and everything a resume needs
    assert load_checkpoint(trained["model"], resolve=False)["step"] == 2
    state = load_training_state(trained["last"])
    assert {"optimizer", "scheduler", "torch_rng", "history"} <= set(state)


def test_a_corrupt_checkpoint_is_a_read_error_not_a_refusal(trained, tmp_path):
    cut = tmp_path / "cut.pt"
    cut.write_bytes(trained["model"].read_bytes()[:200])
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint at all")
    for path in (cut, junk):
        with pytest.raises(ValueError, match="could not read checkpoint .*corrupt, truncated") as exc:
            load_checkpoint(path, resolve=False)
        assert "refused" not in str(exc.value) and "\n" not in str(exc.value)


_EPS = b"""%!PS-Adobe-3.0 EPSF-3.0
%%BoundingBox: 0 0 4 4
%ImageData: 4 4 8 1 0 1 1 "beginimage"
%%EndComments
showpage
%%EOF
"""


def test_an_eps_file_named_png_is_not_rendered(tmp_path, monkeypatch):
    """Pillow picks its decoder by content, and renders EPS by running Ghostscript on its PostScript."""
    eps = pytest.importorskip("PIL.EpsImagePlugin")
    marker = tmp_path / "ghostscript-ran"

    def ghostscript(*args, **kwargs):  # stands in for the external program
        marker.touch()
        raise OSError("no Ghostscript in tests")

    monkeypatch.setattr(eps, "Ghostscript", ghostscript)
    path = tmp_path / "xray.png"
    path.write_bytes(_EPS)
    with pytest.raises(ValueError, match="could not read image"):
        load_image(path)
    assert not marker.exists()


def test_a_yaml_config_builds_no_python_objects(tmp_path):
    pytest.importorskip("yaml")
    marker = tmp_path / "yaml-ran"
    cfg = tmp_path / "c.yaml"
    cfg.write_text(f"train:\n  steps: !!python/object/apply:os.system ['touch {marker}']\n")
    with pytest.raises(C.ConfigError):
        C.load_config_file(cfg)
    assert not marker.exists()
