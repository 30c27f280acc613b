"""Configuration: the paper's defaults, TOML merging, and one clear error per problem."""

from __future__ import annotations

import tomllib

import pytest

from harvester.config import (
    Config,
    ConfigError,
    SeparationParams,
    config_from_mapping,
    config_to_toml,
    load_config,
)


def test_defaults_are_the_papers():
    c = Config()
    s = c.separation
    assert (s.t_h, s.r, s.a_h, s.n_hp, s.a_u, s.n_up, s.l) == (4, 0.050, 0.020, 5, 0.005, 5, 0.050)
    assert c.roi.thresholds == (200, 100, 100, 300)
    assert c.roi.reference_resolution == (1280, 720)
    assert c.camera.width == 1280 and c.camera.height == 720
    assert c.backend.name == "sim"
    assert isinstance(s, SeparationParams)


def test_toml_is_merged_over_the_defaults(tmp_path):
    f = tmp_path / "robot.toml"
    f.write_text("[separation]\nr = 0.04\nn_hp = 7\n[roi]\nthresholds = [10, 20, 30, 40]\n")
    c = load_config(f)
    assert c.separation.r == 0.04 and c.separation.n_hp == 7
    assert c.separation.a_h == 0.020  # untouched keys keep their defaults
    assert c.roi.thresholds == (10, 20, 30, 40)
    assert c.arm == Config().arm


def test_integers_are_accepted_for_floats():
    c = config_from_mapping({"separation": {"r": 1e-2}, "motion": {"control_rate_hz": 500}})
    assert c.motion.control_rate_hz == 500.0 and isinstance(c.motion.control_rate_hz, float)


@pytest.mark.parametrize(
    ("text", "key", "problem"),
    [
        ("[separation]\nrr = 1\n", "separation.rr", "unknown key; did you mean 'r'?"),
        ("[seperation]\nr = 1\n", "seperation", "unknown section; did you mean 'separation'?"),
        ("[separation]\nr = -0.05\n", "separation.r", "must be > 0 (got -0.05)"),
        ("[separation]\nn_hp = 2.5\n", "separation.n_hp", "expected an integer, got float 2.5"),
        ("[separation]\nt_h = true\n", "separation.t_h", "expected an integer, got bool True"),
        ('[separation]\nr = "big"\n', "separation.r", "expected a number, got str 'big'"),
        ("[separation]\nr = nan\n", "separation.r", "expected a finite number, got nan"),
        ("[roi]\nthresholds = [1, 2]\n", "roi.thresholds", "expected an array of 4 values, got 2"),
        ("[roi]\nthresholds = [1, 2, 0, 4]\n", "roi.thresholds", "element 2 must be >= 1 (got 0)"),
        ('[arm]\nelbow = "up"\n', "arm.elbow", "must be one of left, right (got 'up')"),
        ("[arm]\njoint_min = [3, -2.6, 0]\n", "arm.joint_min", "element 0 must be below"),
        ("separation = 3\n", "separation", "expected a table [separation], got int 3"),
        ("[camera]\nmin_depth = 3.0\n", "camera.min_depth", "must be below max_depth"),
    ],
)
def test_bad_values_name_file_key_and_problem(tmp_path, text, key, problem):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_config(f)
    msg = str(info.value)
    assert msg.startswith(f"{f}: {key}: ")
    assert problem in msg
    assert "\n" not in msg


def test_unreadable_and_invalid_files(tmp_path):
    with pytest.raises(ConfigError, match="cannot read the file"):
        load_config(tmp_path / "missing.toml")
    f = tmp_path / "broken.toml"
    f.write_text("[separation\nr = 1\n")
    with pytest.raises(ConfigError, match=r"broken.toml: invalid TOML"):
        load_config(f)
    g = tmp_path / "binary.toml"
    g.write_bytes(b"\xff\xfe\x00")
    with pytest.raises(ConfigError, match="not a UTF-8 text file"):
        load_config(g)


def test_config_to_toml_round_trips():
    c = config_from_mapping({"separation": {"r": 0.03}, "backend": {"port": 'a"b\\c'}})
    text = config_to_toml(c)
    assert config_from_mapping(tomllib.loads(text)) == c
    assert "[separation]" in text and "r = 0.03" in text


def test_config_is_frozen():
    c = Config()
    with pytest.raises(AttributeError):
        c.separation.r = 1.0  # type: ignore[misc]


# --------------------------------------------------------------------------------------
# Hostile files: both loaders (configuration and calibration) refuse them in one line
# --------------------------------------------------------------------------------------


def _valid_calibration() -> str:
    from calibration.files import Calibration, Measurement, Residuals, calibration_to_toml
    from harvester.geometry import Transform
    from harvester.hardware import CameraIntrinsics

    return calibration_to_toml(Calibration(
        CameraIntrinsics(1280, 720, 915.0, 915.0, 640.0, 360.0), "sim", Transform.identity(),
        Measurement("2025-06-01T10:00:00+00:00", poses=16, poses_used=15),
        Residuals(0.0004, 0.0009, 7, 0.002),
    ))


#: A calibration file every check accepts (its last table is ``[residuals]``).
VALID_CALIBRATION = _valid_calibration()


def _loaders():
    from calibration.files import CalibrationError, load_calibration

    return [(load_config, ConfigError), (load_calibration, CalibrationError)]


HOSTILE = {
    "400-digit integer for a float": ("[separation]\nr = 1" + "0" * 400 + "\n",
                                      "value out of range"),
    "400-digit integer for an integer": ("[separation]\nn_hp = 1" + "0" * 400 + "\n",
                                         "value out of range"),
    "5000-digit integer": ("x = 1" + "0" * 5000 + "\n", "value out of range"),
    "3000 nested arrays": ("x = " + "[" * 3000 + "\n", "nesting too deep"),
    "3000 nested inline tables": ("x = " + "{a = " * 3000 + "\n", "nesting too deep"),
}


@pytest.mark.parametrize("case", sorted(HOSTILE))
@pytest.mark.parametrize("which", [0, 1], ids=["config", "calibration"])
def test_overflow_and_deep_nesting_are_one_line_errors(tmp_path, case, which):
    text, problem = HOSTILE[case]
    if which == 1 and case.startswith("400"):  # the calibration file's own number keys
        text = text.replace("[separation]\nr", "format = 1\n[intrinsics]\nfx").replace(
            "n_hp", "width"
        )
    load, error = _loaders()[which]
    f = tmp_path / "x.toml"
    f.write_text(text)
    with pytest.raises(error) as info:
        load(f)
    msg = str(info.value)
    assert msg.startswith(f"{f}: ") and problem in msg and "\n" not in msg


@pytest.mark.parametrize("which", [0, 1], ids=["config", "calibration"])
def test_only_regular_files_of_bounded_size_are_read(tmp_path, which):
    import os
    import threading

    load, error = _loaders()[which]
    fifo = tmp_path / "fifo.toml"
    os.mkfifo(fifo)
    result: list[BaseException | None] = []

    def attempt():
        try:
            load(fifo)
            result.append(None)
        except BaseException as exc:  # handed to the test thread
            result.append(exc)

    t = threading.Thread(target=attempt, daemon=True)
    t.start()
    t.join(5.0)
    if t.is_alive():  # unblock the hung reader so the test run can go on
        with open(fifo, "w"):
            pass
        t.join(5.0)
        pytest.fail("reading a FIFO hung")
    assert isinstance(result[0], error) and "not a regular file" in str(result[0])
    assert str(result[0]).startswith(f"{fifo}: ")
    for special in (tmp_path, "/dev/zero", "/dev/null"):
        with pytest.raises(error, match="not a regular file") as info:
            load(special)
        assert str(info.value).startswith(f"{special}: ")
    huge = tmp_path / "huge.toml"
    with open(huge, "wb") as f:
        f.truncate(2**31)  # sparse: 2 GiB the loader must not read
    with pytest.raises(error, match="larger than") as info:
        load(huge)
    assert str(info.value).startswith(f"{huge}: ") and "\n" not in str(info.value)
    growing = tmp_path / "ok.toml"
    growing.write_text("# " + "x" * 1000 + "\n")
    load_config(growing)  # a comment-only file is fine


@pytest.mark.parametrize("which", [0, 1], ids=["config", "calibration"])
def test_a_key_with_a_newline_still_gives_one_line(tmp_path, which):
    load, error = _loaders()[which]
    f = tmp_path / "nl.toml"
    if which == 1:
        f.write_text(VALID_CALIBRATION + '"r\\nx" = 1\n')  # into [residuals], checked last
    else:
        f.write_text('"sepa\\nration" = 1\n[separation]\n"r\\nx" = 1\n')
    with pytest.raises(error) as info:
        load(f)
    assert "\n" not in str(info.value) and str(info.value).startswith(f"{f}: ")
