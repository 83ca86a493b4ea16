"""The optional extras' code paths, each with its package: YAML configs, figures (matplotlib), DICOM X-rays
(pydicom) and TensorBoard logs. Marked ``extras``; each skips without its package (fails under
``MVREG_REQUIRE_EXTRAS=1``, as in the CI extras stage)."""

import json

import numpy as np
import pytest

from mvreg import evaluate as E
from mvreg import preprocess as P
from mvreg import register as R
from mvreg import simulate as S
from tests._extras import require

pytestmark = pytest.mark.extras


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim_extras")
    assert S.main(["--out", str(out), "--size", "24", "--phantom-shape", "24", "--seed", "1"]) == 0
    return out


def test_yaml_config_for_register(sim, tmp_path):
    require("yaml")
    cfg = tmp_path / "reg.yaml"
    cfg.write_text(
        "register:\n"
        f"  images: [{sim / 'view0.npy'}, {sim / 'view1.npy'}]\n"
        f"  detector: {sim / 'detector.json'}\n  init_poses: {sim / 'truth.json'}\n"
        "  phantom_shape: 24\n  iterations: 3\n  device: cpu\n"
    )
    out = tmp_path / "r.json"
    assert R.main(["--config", str(cfg), "--out", str(out)]) in (0, 1, 3)
    assert json.loads(out.read_text())["config"]["local"]["iterations"] == 3


def test_register_and_evaluate_figures(sim, tmp_path):
    require("matplotlib")
    fig = tmp_path / "fig"
    args = ["--images", str(sim / "view0.npy"), str(sim / "view1.npy"), "--detector", str(sim / "detector.json"),
            "--init-poses", str(sim / "truth.json"), "--true-poses", str(sim / "truth.json"),
            "--phantom-shape", "24", "--preset", "paper", "--iterations", "2", "--device", "cpu",
            "--out", str(tmp_path / "r.json"),
            "--figures", str(fig)]  # fmt: skip
    assert R.main(args) in (0, 1, 3)
    pngs = sorted(fig.glob("*.png"))
    assert pngs and all(p.stat().st_size > 1000 for p in pngs)
    out = tmp_path / "ev"
    assert E.main(["--init-noise", "1,5", "--pairs", "2", "--size", "24", "--phantom-shape", "24",
                   "--preset", "paper", "--iterations", "2", "--device", "cpu", "--out", str(out),
                   "--figures"]) == 0  # fmt: skip
    assert (out / "mtre_boxplot.png").stat().st_size > 1000
    # the overlays --help promises: worst and best cases, DRR edges over the X-ray
    assert (out / "overlays_perturbed_truth.png").stat().st_size > 1000


def test_dicom_xray_with_geometry_tags(tmp_path):
    pydicom = require("pydicom")
    from tests.mvreg.dicom_fixture import write_xray

    img = (np.arange(20 * 30, dtype=np.uint16).reshape(20, 30) * 7) % 4000
    path = write_xray(tmp_path / "x.dcm", img, sdd=1020.0, spacing=(0.3, 0.25), slope=2.0, intercept=-10.0)
    arr, meta = P.load_image(path)
    assert pydicom.dcmread(str(path)).Modality == "RF"
    np.testing.assert_allclose(arr, img.astype(np.float32) * 2 - 10)
    assert (meta["sdd"], meta["row_spacing"], meta["col_spacing"]) == (1020.0, 0.3, 0.25)


def test_tensorboard_scalars(tmp_path):
    require("tensorboard")
    from tests.mvreg.conftest import tiny_train

    tiny_train(tmp_path / "tb", steps=2)
    events = list((tmp_path / "tb" / "tensorboard").glob("events.out.tfevents.*"))
    assert events and events[0].stat().st_size > 100
