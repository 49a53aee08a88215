import numpy as np
import pytest
from specs import ALL_SMALL

from qsr_kinematics.errors import QSRKError
from qsr_kinematics.model_io import Model, load_model, save_model
from qsr_kinematics.sampling import random_params
from qsr_kinematics.spec import qsrnet


@pytest.mark.parametrize("spec", ALL_SMALL + [qsrnet()], ids=lambda s: s.name)
def test_round_trip_is_bit_identical(tmp_path, spec):
    params = random_params(spec, 7)
    save_model(Model(spec, params, {"method": "test", "n": np.int64(3)}), tmp_path / "m.npz")
    back = load_model(tmp_path / "m.npz")
    assert back.spec == spec and back.info == {"method": "test", "n": 3}
    import jax

    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(back.params), strict=True):
        assert np.asarray(a).dtype == np.asarray(b).dtype
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary left behind


def test_an_upper_case_suffix_writes_the_model_under_its_name(tmp_path):
    """np.savez given a name appends ".npz" unless it ends so: a model saved as m.NPZ went to a hidden
    temporary "....partial.NPZ.npz", and the empty temporary was renamed to m.NPZ (fit said it wrote it)."""
    spec = ALL_SMALL[0]
    params = random_params(spec, 1)
    save_model(Model(spec, params), tmp_path / "m.NPZ")
    back = load_model(tmp_path / "m.NPZ")
    np.testing.assert_array_equal(np.asarray(back.params.initial[0]), np.asarray(params.initial[0]))
    assert [p.name for p in tmp_path.iterdir()] == ["m.NPZ"]


def test_bad_model_files(tmp_path):
    with pytest.raises(QSRKError, match="no such model file"):
        load_model(tmp_path / "none.npz")
    (tmp_path / "folder.npz").mkdir()
    with pytest.raises(QSRKError, match="folder.npz: expected a model file, got a folder"):
        load_model(tmp_path / "folder.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(QSRKError, match="not a qsr-kinematics model file"):
        load_model(tmp_path / "junk.npz")
    np.savez(tmp_path / "other.npz", a=np.zeros(3))
    with pytest.raises(QSRKError, match="no format/spec"):
        load_model(tmp_path / "other.npz")
    spec = qsrnet()
    params = random_params(spec, 1)
    save_model(Model(spec, params), tmp_path / "bad.npz")
    with np.load(tmp_path / "bad.npz") as z:  # a Model validates its params, so corrupt the file itself
        arrays = dict(z)
    arrays["transitions.0"] = arrays["transitions.0"] * 2
    np.savez(tmp_path / "bad.npz", **arrays)
    with pytest.raises(QSRKError, match=r"bad.npz.transitions\[R\]: expected rows summing to 1"):
        load_model(tmp_path / "bad.npz")
