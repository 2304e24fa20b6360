"""The names that left syndist.losses (for syndist.robust_loss, appendix D) and syndist.deploy (for
syndist.recording, syndist.onnx_export and syndist.predict) still answer at their old place, with a
DeprecationWarning naming the new one; the names syndist.losses imports from syndist.robust_loss answer without."""

import importlib
import re
import warnings

import pytest

MOVED = {
    "syndist.losses": {
        "syndist.robust_loss": ("general_loss_derivative", "PARTITION_KNOTS", "partition_coordinate",
                                "partition_singular_part", "integrate_log_partition", "partition_knots",
                                "make_partition_table", "partition_table_source", "partition_table"),
    },
    "syndist.deploy": {
        "syndist.recording": ("NOMINAL_SPEED_KMH", "FRAME_SUFFIXES", "RecordingError", "ImportSummary",
                              "still_looking_pairs", "import_recording", "SpeedLog", "read_speed_log",
                              "EARTH_RADIUS_M", "haversine_distance", "read_gps_track"),
        "syndist.onnx_export": ("pixel_adaptive_conv2d_shifted", "exportable_layers", "InferenceNetwork",
                                "export_onnx", "load_state_dict_file", "load_network"),
        "syndist.predict": ("VIDEO_SUFFIXES", "read_camera_file", "prediction_camera", "network_input",
                            "prediction_images", "PredictionSummary", "predict_recording"),
    },
}
CASES = [(old, new, name) for old, targets in MOVED.items() for new, names in targets.items() for name in names]


@pytest.mark.parametrize("old, new, name", CASES)
def test_a_moved_name_answers_with_a_warning_naming_its_new_module(old, new, name):
    module = importlib.import_module(old)
    with pytest.warns(DeprecationWarning, match=rf"^{re.escape(f'{old}.{name} has moved to {new}.{name}')};"):
        found = getattr(module, name)
    assert found is getattr(importlib.import_module(new), name)


@pytest.mark.parametrize("old, new, name", CASES)
def test_a_moved_name_is_gone_from_its_old_module(old, new, name):
    """Only ``__getattr__`` answers it: the old module does not define it any more."""
    assert name not in vars(importlib.import_module(old))


@pytest.mark.parametrize("name", ["general_loss", "log_partition", "AdaptiveRobustLoss", "PARTITION_ALPHA_MAX"])
def test_the_names_losses_imports_from_robust_loss_answer_without_a_warning(name):
    losses, robust_loss = importlib.import_module("syndist.losses"), importlib.import_module("syndist.robust_loss")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert getattr(losses, name) is getattr(robust_loss, name)


def test_a_from_import_of_a_moved_name_works():
    with pytest.warns(DeprecationWarning, match=r"syndist\.deploy\.export_onnx has moved to syndist\.onnx_export"):
        from syndist.deploy import export_onnx
    from syndist.onnx_export import export_onnx as new

    assert export_onnx is new


@pytest.mark.parametrize("old", list(MOVED))
def test_an_unknown_name_raises_attribute_error(old):
    module = importlib.import_module(old)
    with pytest.raises(AttributeError, match=rf"^module '{re.escape(old)}' has no attribute 'no_such_name'$"):
        module.no_such_name  # noqa: B018
    assert not hasattr(module, "_video_frames")  # private names moved without an entry
