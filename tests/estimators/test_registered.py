"""The registered estimator: a base's out-of-plane motion with in-plane motion by registration,
through the protocol, its JSON file (relative base), the bundled default, and its errors."""
import json
import os

import numpy as np
import pytest

from dc2core.errors import FileFormatError
from dc2core.estimators import DEFAULT, LinearMotion, RegisteredEstimator, load_estimator
from dc2core.estimators.registration import RegistrationEstimator
from dc2core.geometry import integrate, params_to_matrix
from dc2core.sweep import Sweep

from tests.estimators.test_registration import render, volume  # noqa: F401 - the speckle volume fixture
from tests.tinymodel import save_tiny_model

GAPS = np.array([[0.10, -0.05, 0.02, 0.0, 0.0, 0.4]] * 5 + [[-0.06, 0.08, 0.03, 0.0, 0.0, -0.3]] * 4)


@pytest.fixture(scope="module")
def sweep(volume):  # noqa: F811
    poses = integrate(GAPS, anchor=params_to_matrix([1.0, 1.5, 0, 0, 0, 0]))
    return Sweep(render(volume, poses, (0.25, 0.25)), (0.25, 0.25), poses=poses)


def test_in_plane_from_registration_out_of_plane_from_the_base(sweep):
    base = LinearMotion()  # the sweep's own mean motion: a base with known output
    base.fit([sweep])
    est = RegisteredEstimator(base).predict(sweep.with_(poses=None))
    reg = RegistrationEstimator().predict(sweep.with_(poses=None))
    plain = base.predict(sweep.with_(poses=None))
    np.testing.assert_allclose(est.params[:, [0, 1, 5]], reg.params[:, [0, 1, 5]])
    np.testing.assert_allclose(est.params[:, 2:5], plain.params[:, 2:5])
    # the registration, not the mean, follows the turn of the in-plane motion
    assert np.abs(est.params[:, [0, 1, 5]] - GAPS[:, [0, 1, 5]]).max() < 0.05
    assert np.abs(plain.params[:, [0, 1, 5]] - GAPS[:, [0, 1, 5]]).max() > 0.1
    assert est.details["inplane"] == "registration"


def test_json_with_a_relative_base_loads_from_anywhere(tmp_path, sweep, monkeypatch):
    folder = tmp_path / "models"
    folder.mkdir()
    save_tiny_model(folder / "net.safetensors", [0.1] * 6)
    spec = folder / "net_registered.json"
    spec.write_text(json.dumps({"kind": "registered", "base": "net.safetensors", "registration": {"levels": 2}}))
    monkeypatch.chdir(tmp_path)
    os.makedirs("elsewhere")
    monkeypatch.chdir("elsewhere")
    est = load_estimator(spec)
    assert isinstance(est, RegisteredEstimator) and est.registration.levels == 2
    d = est.describe()
    assert d["kind"] == "registered" and d["out_of_plane"] == "learned" and d["path"] == str(spec)
    assert d["base"]["path"].endswith("net.safetensors") and not d["bundled"]
    out = est.predict(sweep.with_(poses=None))
    assert out.params.shape == (len(GAPS), 6) and np.isfinite(out.params).all()
    assert est.to_dict()["base"] == "net.safetensors"  # saved as it was given


@pytest.mark.parametrize("spec, why", [
    ({"kind": "registered"}, "needs 'base'"),
    ({"kind": "registered", "base": "missing.safetensors"}, "missing.safetensors"),
    ({"kind": "registered", "base": "self.json"}, "cannot itself be registered"),
    ({"kind": "registered", "base": "net.safetensors", "registration": {"bogus": 1}}, "bogus"),
])
def test_bad_registered_files_name_the_file(tmp_path, spec, why):
    save_tiny_model(tmp_path / "net.safetensors", [0.1] * 6)
    (tmp_path / "self.json").write_text(json.dumps({"kind": "registered", "base": "net.safetensors"}))
    p = tmp_path / "bad.json"
    p.write_text(json.dumps(spec))
    with pytest.raises(FileFormatError) as e:
        load_estimator(p)
    assert why in str(e.value) and "bad.json" in str(e.value)


def test_the_default_is_the_bundled_network_with_registration_in_plane():
    est = load_estimator(None)
    assert isinstance(est, RegisteredEstimator) and est.path == str(DEFAULT)
    d = est.describe()
    assert d["bundled"] and d["base"]["bundled"] and d["base"]["method"] == "dc2net"


def test_a_field_too_small_to_register_keeps_the_base_in_plane_and_says_so(sweep):
    base = LinearMotion()
    base.fit([sweep])
    tiny = np.zeros(sweep.shape, bool)
    tiny[10:14, 10:14] = True  # 16 pixels: below what registration needs
    s = sweep.with_(poses=None, field=tiny)
    est = RegisteredEstimator(base).predict(s)
    np.testing.assert_allclose(est.params, base.predict(s).params)
    assert est.details["inplane"] == "base"
    assert any("registration: not used" in w and "too small" in w for w in est.warnings)
