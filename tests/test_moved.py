"""Names that moved to another module still answer at their old place, with a warning naming the new one."""

import importlib
import types

import pytest

from syndist.moved import moved_names

MOVED_FROM_CAMERA = {
    "syndist.lens": ("rho_derivative", "fisheye_project_autograd", "solve_rho", "FisheyeProjection",
                     "INVERSE_TABLE_SIZE", "INVERSE_TABLE_CACHE", "invert_rho"),
    "syndist.camera_opencv": ("OPENCV_MAX_ANGLE", "LensFitReport", "LensFitError", "kannala_brandt_radius",
                              "kannala_brandt_field_of_view", "fit_woodscape_to_opencv", "fisheye_from_opencv",
                              "OpenCVFisheye", "fisheye_to_opencv", "read_opencv_fisheye",
                              "write_opencv_fisheye", "fisheye_from_opencv_file"),
}


@pytest.mark.parametrize("new, name", [(new, name) for new, names in MOVED_FROM_CAMERA.items() for name in names])
def test_old_camera_names_answer_with_a_warning(new, name):
    camera = importlib.import_module("syndist.camera")
    with pytest.warns(DeprecationWarning, match=rf"syndist\.camera\.{name} has moved to {new}\.{name}"):
        found = getattr(camera, name)
    assert found is getattr(importlib.import_module(new), name)


def test_from_import_of_an_old_name_works():
    with pytest.warns(DeprecationWarning, match="moved to syndist.camera_opencv"):
        from syndist.camera import fit_woodscape_to_opencv
    from syndist.camera_opencv import fit_woodscape_to_opencv as new
    assert fit_woodscape_to_opencv is new


def test_names_the_camera_module_uses_need_no_warning(recwarn):
    import syndist.camera
    import syndist.lens
    assert syndist.camera.rho is syndist.lens.rho and syndist.camera.theta_max_of is syndist.lens.theta_max_of
    assert not [w for w in recwarn if issubclass(w.category, DeprecationWarning)]


def test_an_unknown_name_still_raises_attribute_error():
    import syndist.camera
    with pytest.raises(AttributeError, match="module 'syndist.camera' has no attribute 'no_such_thing'"):
        syndist.camera.no_such_thing  # noqa: B018


def test_moved_names_on_a_module_of_its_own():
    old = types.ModuleType("old_place")
    old.__getattr__ = moved_names("old_place", {"sqrt": "math"})
    with pytest.warns(DeprecationWarning, match=r"old_place\.sqrt has moved to math\.sqrt"):
        assert old.sqrt(16.0) == 4.0
    with pytest.raises(AttributeError, match="module 'old_place' has no attribute 'cos'"):
        old.cos  # noqa: B018


def test_an_old_configuration_key_is_read_as_the_new_one(tmp_path):
    from syndist.config import load_config
    path = tmp_path / "old.yaml"
    path.write_text("model:\n  depth: 50\n")
    with pytest.warns(DeprecationWarning, match=r"model\.depth is now model\.encoder_depth"):
        config = load_config(path)
    assert config.model.encoder_depth == 50
    with pytest.warns(DeprecationWarning, match=r"model\.depth is now model\.encoder_depth"):
        assert load_config(None, ["model.depth=50"]).model.encoder_depth == 50


def test_both_names_of_a_renamed_key_are_refused(tmp_path):
    from syndist.config import ConfigError, load_config
    path = tmp_path / "both.yaml"
    path.write_text("model:\n  depth: 50\n  encoder_depth: 18\n")
    with pytest.raises(ConfigError, match=r"^model\.depth: the old name of model\.encoder_depth, given beside it; "
                                          r"keep model\.encoder_depth$"):
        load_config(path)


def test_the_old_attribute_of_the_network_configuration_answers_with_a_warning():
    from syndist.models.syndistnet import SynDistNetConfig
    with pytest.warns(DeprecationWarning, match=r"SynDistNetConfig\.depth is now SynDistNetConfig\.encoder_depth"):
        assert SynDistNetConfig(encoder_depth=50, use_attention=False).depth == 50


def test_a_checkpoint_configuration_with_the_old_key_loads():
    from syndist.config import TrainConfig, config_from_dict, config_to_dict
    stored = config_to_dict(TrainConfig())
    stored["model"] = {("depth" if k == "encoder_depth" else k): v for k, v in stored["model"].items()}
    with pytest.warns(DeprecationWarning, match="model.depth is now model.encoder_depth"):
        assert config_from_dict(TrainConfig, stored) == TrainConfig()
