import pytest

from app.config import SettingsError, load_settings, parse_assignments
from core.settings import Settings


def test_defaults_are_the_simulated_rig():
    s = Settings()
    assert s.simulated
    assert s.server.host == "127.0.0.1"
    assert s.work_zone.home_m == (0.5, 0.0, 0.45)


def test_toml_file_and_overrides(tmp_path):
    f = tmp_path / "rig.toml"
    f.write_text("[robot.rsi]\ncycle_ms = 4\n[controller]\ndelta_z_m = 0.04\n")
    s = load_settings(f, {"controller.delta_z_m": "0.03"}, environ={})
    assert s.robot.rsi.cycle_ms == 4
    assert s.controller.delta_z_m == 0.03


def test_environment_aliases_and_nested(tmp_path):
    env = {
        "JUGGLER_TOKEN": "s3cret",
        "JUGGLER_RECORDINGS_DIR": str(tmp_path),
        "JUGGLER_ROBOT__RSI__CYCLE_MS": "4",
        "OTHER": "x",
    }
    s = load_settings(environ=env)
    assert s.server.token.get_secret_value() == "s3cret"
    assert s.recordings.dir == tmp_path
    assert s.robot.rsi.cycle_ms == 4


def test_command_line_beats_environment():
    s = load_settings(overrides={"server.port": "9001"}, environ={"JUGGLER_PORT": "9000"})
    assert s.server.port == 9001


@pytest.mark.parametrize(
    ("overrides", "pattern"),
    [
        ({"camera_rig.rate_hz": "5000"}, r"camera_rig\.rate_hz: .*less than or equal to 1000"),
        ({"robot.rsi.cycle_ms": "7"}, r"robot\.rsi\.cycle_ms: Input should be 4 or 12, got 7"),
        ({"controller.delta_z_m": "-1"}, r"controller\.delta_z_m: .*greater than or equal to 0"),
        ({"server.bogus": "1"}, r"server\.bogus: Extra inputs are not permitted"),
        ({"work_zone.z_min_m": "0.5"}, r"work_zone.*z_min_m < home_m\[2\]"),
    ],
)
def test_bad_values_name_the_field_and_range(overrides, pattern):
    with pytest.raises(SettingsError, match=pattern):
        load_settings(overrides=overrides, environ={})


def test_bad_file_is_named(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text("[robot\n")
    with pytest.raises(SettingsError, match=r"bad\.toml: not valid TOML"):
        load_settings(f, environ={})
    with pytest.raises(SettingsError, match="not found"):
        load_settings(tmp_path / "missing.toml", environ={})
    f.write_text("[camera_rig]\nwidth = 'wide'\n")
    with pytest.raises(SettingsError, match=r"camera_rig\.width: .*integer"):
        load_settings(f, environ={})


def test_set_flag_syntax():
    assert parse_assignments(["a.b=1", "c = x"]) == {"a.b": "1", "c": " x"}
    with pytest.raises(SettingsError, match="NAME=VALUE"):
        parse_assignments(["nonsense"])


def test_settings_are_frozen():
    s = Settings()
    with pytest.raises(Exception, match="frozen"):
        s.controller.delta_z_m = 1.0  # type: ignore[misc]


def test_a_target_out_of_bounds_is_refused_when_the_settings_load(tmp_path):
    """The runtime's parameters are bounded as the settings are: a config the settings accept
    starts a runtime (params_from_settings raised at start before)."""
    f = tmp_path / "far.toml"
    f.write_text("[controller]\ntarget_m = [1.2, 0.8]\n")
    with pytest.raises(SettingsError) as err:
        load_settings(f, environ={})
    msg = str(err.value)
    assert "controller.target_m.0: Input should be less than or equal to 1, got 1.2" in msg
    assert "controller.target_m.1: Input should be less than or equal to 0.5, got 0.8" in msg
    with pytest.raises(SettingsError, match=r"target_m\.1: .*\(from command line\)"):
        load_settings(overrides={"controller.target_m": "[0.5, -0.6]"}, environ={})


# TunableParams field → where it lives in the settings (index: an item of a tuple)
_TUNABLE_PATHS = {
    "pid_kp": ("controller", "pid_kp"),
    "pid_ki": ("controller", "pid_ki"),
    "pid_kd": ("controller", "pid_kd"),
    "t0_s": ("controller", "t0_s"),
    "delta_t_s": ("controller", "delta_t_s"),
    "delta_z_m": ("controller", "delta_z_m"),
    "impact_height_m": ("controller", "impact_height_m"),
    "target_x_m": ("controller", "target_m", 0),
    "target_y_m": ("controller", "target_m", 1),
    "drag_coefficient": ("air", "drag_coefficient"),
    "magnus_coefficient": ("air", "magnus_coefficient"),
    "converge_pos_std_m": ("controller", "converge_pos_std_m"),
    "converge_time_std_s": ("controller", "converge_time_std_s"),
    "apex_height_m": ("controller", "apex_height_m"),
}


def _with(settings_tree: dict, path: tuple, value: float) -> dict:
    tree = {k: dict(v) if isinstance(v, dict) else v for k, v in settings_tree.items()}
    section, name, *index = path
    if index:
        items = list(tree[section][name])
        items[index[0]] = value
        value = items
    tree[section][name] = value
    return tree


def test_every_tunable_bound_is_the_settings_bound():
    """At each edge of each tunable: the settings accept it exactly when the parameters do,
    and what the settings accept maps to parameters (no runtime start can fail on them)."""
    from pydantic import ValidationError

    from app.loop import apply_params, params_from_settings
    from app.state import TunableParams
    from core.settings import Settings

    base = Settings()
    tree = base.model_dump()
    params = params_from_settings(base)
    props = TunableParams.model_json_schema()["properties"]
    assert set(_TUNABLE_PATHS) | {"predictor"} == set(props)
    for name, path in _TUNABLE_PATHS.items():
        schema = props[name]["anyOf"][0] if "anyOf" in props[name] else props[name]
        lo = schema.get("minimum", schema.get("exclusiveMinimum"))
        hi = schema["maximum"]
        for value, ok in (
            (hi, True),
            (hi + 1e-9, False),
            (lo - 1e-9, False),
            (lo, "minimum" in schema),
        ):
            try:
                settings = Settings.model_validate(_with(tree, path, value))
            except ValidationError:
                settings = None
            assert (settings is not None) is ok, (name, value)
            try:
                p = params.model_copy(update={name: value})
                p = TunableParams.model_validate(p.model_dump())
            except ValidationError:
                p = None
            assert (p is not None) is ok, (name, value)
            if ok:
                assert getattr(params_from_settings(settings), name) == value
                assert params_from_settings(apply_params(base, p)) == p
