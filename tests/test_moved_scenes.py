"""The names that moved out of syndist.scenes (and WoodScape's crop boxes out of syndist.data) still answer at
their old place for one release, with a DeprecationWarning naming the new one, and are the new module's very
objects."""

import importlib

import pytest

MOVED_FROM_SCENES = {
    "syndist.woodscape": ("CLASS_NAMES", "NUM_CLASSES", "VOID", "ROAD", "LANEMARKS", "CURB", "PERSON", "RIDER",
                          "VEHICLES", "BICYCLE", "MOTORCYCLE", "TRAFFIC_SIGN", "DYNAMIC_CLASSES", "CLASS_COLOURS",
                          "WOODSCAPE_CAMERAS", "WOODSCAPE_CALIBRATIONS", "woodscape_camera"),
    "syndist.world.rig": ("FRAME_INTERVAL_US", "KITTI_P_RECT_02", "KITTI_SIZE", "KITTI_MOUNT", "kitti_camera",
                          "vehicle_from_camera"),
    "syndist.world.textures": ("MATERIALS", "ASPHALT", "PAINT", "PAVING", "CURB_STONE", "BRICK", "PLASTER",
                               "OFFICE", "ROOF", "CAR_PAINT", "GLASS", "RUBBER", "FABRIC", "SKIN", "METAL", "SIGN",
                               "CLOUDS", "TINTED", "TILE_METRES", "material_albedo", "TextureAtlas"),
    "syndist.world.raycast": ("BOX", "CYLINDER_Z", "CYLINDER_Y", "MISS", "box_hits", "cylinder_hits",
                              "primitive_hits", "tile_bounds", "primitive_bounds", "candidate_pairs", "GROUND",
                              "SKY", "trace_bundles", "bundle_side", "trace"),
    "syndist.world.city": ("Route", "plan_route", "FACADES", "CLOTHES"),
    "syndist.world.renderer": ("SUN", "AMBIENT", "Render", "street_paint", "surface", "shade", "edge_pixels"),
    "syndist.writers": ("GenerateConfig", "write_png", "write_json", "to_uint8", "encode_range", "drive_kind",
                        "drive_world", "generate_dataset", "KITTI_DATE", "KITTI_ORIGIN", "latlon_of"),
}
STILL_IN_SCENES = {  # imported by what stays in syndist.scenes, for its own use: no warning
    "syndist.world.rig": ("FRAME_INTERVAL",),
    "syndist.world.city": ("StreetLayout", "CAR_COLOURS", "Agents"),
    "syndist.world.raycast": ("Primitives", "PrimitiveBuilder"),
    "syndist.world.renderer": ("World", "View", "render"),
}
DEFINED_IN_SCENES = ("FramePair", "relative_pose", "sample_pair", "with_lead_vehicle", "render_pair")
MOVED_FROM_DATA = {"syndist.woodscape": ("WOODSCAPE_SECOND_CAR_CROPS", "WOODSCAPE_SECOND_CAR_FIRST_FRAME")}
STILL_IN_DATA = {"syndist.woodscape": ("WOODSCAPE_SIZE", "WOODSCAPE_CROPS", "WOODSCAPE_CAR_CROPS", "NUM_CLASSES",
                                       "WOODSCAPE_CAMERAS")}

# every public module-level name syndist.scenes defined before the split (95 names)
OLD_SCENES_NAMES = {name for table in (MOVED_FROM_SCENES, STILL_IN_SCENES) for names in table.values()
                    for name in names} | set(DEFINED_IN_SCENES)


def _cases(table):
    return [(new, name) for new, names in table.items() for name in names]


@pytest.mark.parametrize("old, new, name", [("syndist.scenes", *case) for case in _cases(MOVED_FROM_SCENES)]
                         + [("syndist.data", *case) for case in _cases(MOVED_FROM_DATA)])
def test_an_old_name_answers_with_a_warning_and_is_the_new_object(old, new, name):
    module = importlib.import_module(old)
    assert name not in vars(module)  # answered by __getattr__, not a copy
    with pytest.warns(DeprecationWarning, match=rf"^{old}\.{name} has moved to {new}\.{name}; "):
        found = getattr(module, name)
    assert found is getattr(importlib.import_module(new), name)


@pytest.mark.parametrize("old, new, name", [("syndist.scenes", *case) for case in _cases(STILL_IN_SCENES)]
                         + [("syndist.data", *case) for case in _cases(STILL_IN_DATA)])
def test_a_name_the_old_module_imports_is_the_new_object_without_a_warning(old, new, name, recwarn):
    assert getattr(importlib.import_module(old), name) is getattr(importlib.import_module(new), name)
    assert not [w for w in recwarn if issubclass(w.category, DeprecationWarning)]


def test_every_name_scenes_had_still_answers():
    import syndist.scenes

    assert len(OLD_SCENES_NAMES) == 95
    for name in DEFINED_IN_SCENES:
        assert getattr(syndist.scenes, name).__module__ == "syndist.scenes"
    with pytest.warns(DeprecationWarning):
        missing = [name for name in sorted(OLD_SCENES_NAMES) if not hasattr(syndist.scenes, name)]
    assert not missing


def test_from_import_of_an_old_name_works():
    with pytest.warns(DeprecationWarning, match=r"syndist\.scenes\.generate_dataset has moved to syndist\.writers"):
        from syndist.scenes import generate_dataset
    from syndist.writers import generate_dataset as new
    assert generate_dataset is new


@pytest.mark.parametrize("old", ["syndist.scenes", "syndist.data"])
def test_an_unknown_name_still_raises_attribute_error(old):
    module = importlib.import_module(old)
    with pytest.raises(AttributeError, match=rf"^module '{old}' has no attribute 'no_such_thing'$"):
        module.no_such_thing  # noqa: B018
    assert not hasattr(module, "_calibration")  # a private helper that moved is not answered
