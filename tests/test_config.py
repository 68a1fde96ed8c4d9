"""Configuration: the shipped files load, and malformed configs fail with a message that names
the key, the value and what is allowed."""

import tomllib
from pathlib import Path

import pytest

from app.config import ALICIA_D_TO_PIPER_FACTORS, CONFIG_DIR, ConfigError, load_config, parse_config, with_overrides


def _sim_data() -> dict:
    return tomllib.loads((CONFIG_DIR / "sim.toml").read_text())


def test_shipped_configs_load():
    sim = load_config(CONFIG_DIR / "sim.toml")
    assert sim.simulated and sim.fps == 30
    assert [c.name for c in sim.cameras] == ["front", "wrist"]
    assert sim.isr.d_target == 0.05 and sim.isr.lambda_vel == 1.0 and sim.isr.lambda_acc == 0.01
    assert sim.isr.keyframes == "constrained"
    assert sim.dataset.video_codec == "h264"
    assert sim.raw_dir == sim.dataset.root / sim.dataset.name / "raw"
    assert sim.isr_dir == sim.dataset.root / sim.dataset.name / "isr"
    assert not sim.sim_rig.in_recording_process and sim.sim_rig.runtime_dir.is_absolute()
    assert sim.timing.nice == -5 and sim.timing.session_nice == -5
    real = load_config(CONFIG_DIR / "piper_alicia.toml")
    assert not real.simulated
    assert real.follower.interface == "socketcan" and real.follower.channel == "can0"
    assert all(c.backend == "realsense" and c.serial for c in real.cameras)


def test_task_selects_isr_parameters():
    data = _sim_data()
    data["task"]["key"] = "push_t"
    config = parse_config(data)
    assert config.isr.lambda_acc == 0.03
    assert config.isr.d_target == 0.05


def test_alicia_preset_gives_the_published_factors():
    data = _sim_data()
    data["mapping"] = {"preset": "alicia_d_to_piper"}
    config = parse_config(data)
    assert config.mapping.gain == pytest.approx(ALICIA_D_TO_PIPER_FACTORS)


@pytest.mark.parametrize(
    "section, key, value, fragment",
    [
        ("rig", "fps", 0, "rig.fps = 0: must be >= 1"),
        ("rig", "fps", "thirty", "rig.fps = 'thirty': expected an integer"),
        ("leader", "poll_hz", -5, "leader.poll_hz = -5"),
        ("leader", "protocol", "g9", "allowed values are auto, g3, legacy"),
        ("follower", "speed_percent", 150, "follower.speed_percent = 150: must be <= 100"),
        ("follower", "interface", "socketcan", "the simulated rig needs \"virtual\""),
        ("mapping", "sign", [1, 1, 1], "expected a list of 6 numbers"),
        ("mapping", "sign", [1, 2, 1, 1, 1, 1], "every entry must be 1 or -1"),
        ("mapping", "scale", [1, 1, 0, 1, 1, 1], "every entry must be > 0"),
        ("safety", "max_step_rad", [0.06, 0.06, 0.06, 0.06, 0.06, 2.0], "(0, 0.5] rad per tick"),
        ("safety", "joint_max_rad", [3.0, 3.14, 0, 1.7, 1.2, 2.0], "must lie within the Piper's range"),
        ("safety", "engage_ramp_s", 0, "safety.engage_ramp_s = 0: must be > 0"),
        ("gripper", "stroke_max_m", 0.2, "gripper.stroke_max_m = 0.2: must be <= 0.1"),
        ("isr", "d_target", 0, "isr.d_target = 0: must be > 0"),
        ("isr", "keyframes", "sometimes", "allowed values are reference, constrained, none"),
        ("dataset", "video_codec", "mjpeg", "allowed values are h264"),
        ("dataset", "name", "a/b", "must be a plain directory name"),
        ("dataset", "gop", 0, "dataset.gop = 0: must be >= 1"),
        ("dataset", "gop", 301, "dataset.gop = 301: must be <= 300"),
        ("dataset", "gop", 1.5, "dataset.gop = 1.5: expected an integer"),
        ("daemon", "on_sigterm", "explode", "allowed values are save, discard"),
        ("timing", "session_nice", -21, "timing.session_nice = -21: must be >= -20"),
        ("sim_rig", "runtime_dir", "/tmp/" + "d" * 100, "at most 107 fit a Unix socket"),
        ("sim_rig", "start_timeout_s", 0, "sim_rig.start_timeout_s = 0: must be > 0"),
        ("sim_rig", "in_recording_process", "yes", "sim_rig.in_recording_process = 'yes'"),
    ],
)
def test_bad_values_name_key_value_and_range(section, key, value, fragment):
    data = _sim_data()
    data.setdefault(section, {})[key] = value
    with pytest.raises(ConfigError) as err:
        parse_config(data)
    assert fragment in str(err.value)


def test_raw_video_is_all_intra_by_default_where_the_codec_is_known_to_do_it():
    assert load_config(CONFIG_DIR / "sim.toml").dataset.gop == 1
    assert load_config(CONFIG_DIR / "piper_alicia.toml").dataset.gop == 1
    data = _sim_data()
    del data["dataset"]["gop"]
    for codec in ("h264", "hevc", "libsvtav1", "libaom-av1"):
        data["dataset"].update(video_codec=codec, video_preset="ultrafast" if codec in ("h264", "hevc") else "8")
        assert parse_config(data).dataset.gop == 1, codec
    data["dataset"].update(video_codec="auto", video_preset="8")
    assert parse_config(data).dataset.gop == 2  # a hardware encoder may be picked: lerobot's default
    data["dataset"]["gop"] = 1
    with pytest.raises(ConfigError, match="dataset.gop = 1: all-intra video is verified for h264, libsvtav1, hevc, "
                                          "libaom-av1, not for video_codec = 'auto'"):
        parse_config(data)
    data["dataset"]["gop"] = 4
    assert parse_config(data).dataset.gop == 4


def test_unknown_keys_are_rejected():
    data = _sim_data()
    data["leader"]["pol_hz"] = 100
    with pytest.raises(ConfigError, match=r"unknown key\(s\) in \[leader\]: pol_hz"):
        parse_config(data)


def test_camera_errors():
    data = _sim_data()
    data["cameras"][1]["name"] = "front"
    with pytest.raises(ConfigError, match="names must be unique"):
        parse_config(data)
    data = _sim_data()
    data["cameras"][0]["fps"] = 15
    with pytest.raises(ConfigError, match="fps = 15 is below rig.fps = 30"):
        parse_config(data)
    data = tomllib.loads((CONFIG_DIR / "piper_alicia.toml").read_text())
    del data["cameras"][0]["serial"]
    with pytest.raises(ConfigError, match=r"cameras\[0\].serial is required"):
        parse_config(data)


def test_malformed_toml_and_missing_file(tmp_path: Path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[rig\nfps = 30\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)
    with pytest.raises(ConfigError, match="cannot read config"):
        load_config(tmp_path / "missing.toml")


def test_overrides(tmp_path: Path):
    config = with_overrides(load_config(), root=tmp_path, name="run7")
    assert config.raw_dir == tmp_path / "run7" / "raw"
    with pytest.raises(ConfigError, match="plain directory name"):
        with_overrides(config, name="../x")


def test_the_drivers_name_the_same_installation_positions_and_error_layouts():
    from typing import get_args

    from app.config import ERROR_CODE_LAYOUTS, INSTALLATION_POSITIONS
    from drivers.alicia_d import codec as alicia_codec
    from drivers.piper import INSTALL_POSITIONS

    assert set(INSTALLATION_POSITIONS) == set(INSTALL_POSITIONS)
    assert set(ERROR_CODE_LAYOUTS) == set(get_args(alicia_codec.ErrorCodeLayout))


def test_installation_position_and_error_layout_are_validated(tmp_path):
    data = _sim_data()
    data["follower"]["installation_position"] = "ceiling"
    with pytest.raises(ConfigError, match=r"follower.installation_position = 'ceiling': allowed values are not_set, "
                                          r"horizontal, left_side, right_side"):
        parse_config(data)
    data = _sim_data()
    data["leader"]["error_code_layout"] = "guess"
    with pytest.raises(ConfigError, match="leader.error_code_layout"):
        parse_config(data)
