"""Hardware in the loop: the controller over the real serial drivers and the emulated
firmware (``serial`` and ``hil`` backends, ``drivers/backend.py``).

* lockstep time on small fake devices: the simulation advances only through what the host
  sends, and is read only when the host reads;
* the ``serial`` backend: ports and camera from ``[serial]``, errors that name the key;
* whole harvests (slow): over the serial drivers they end as on the simulated drivers, and
  they are exactly the simulated drivers' harvest seen through a float32 wire (the
  protocol's number format), attempt records and times included;
* the fault campaign over a whole harvest (slow): ``benchmarks/fault_campaign.py``.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import pytest
import structlog
from fakes.link import ARM, LIMITS, MOTION, ZERO, wait_for

import harvester.app.compose as app
from drivers.arm import SerialArm
from drivers.backend import create
from drivers.gripper import SerialGripper
from drivers.link import CommandRefused, SerialLink
from drivers.protocol import NakCode, SimStep, SimTime, decode_frame, encode_frame
from harvester.app.cli import main
from harvester.config import Config, ConfigError, config_from_mapping
from harvester.hardware import (
    Arm,
    CameraIntrinsics,
    Gripper,
    GripperReading,
    JointState,
    RGBDFrame,
)
from harvester.records import AttemptRecord, AttemptStore
from sim_drivers.firmware import FirmwareEmulator, IdealArm, IdealGripper
from sim_drivers.hil import LockstepArm, LockstepGripper, SimulatedClock, create_hil

REPO = Path(__file__).resolve().parents[1]


# ----- lockstep time on fake devices ----------------------------------------------------------


class FakeSim:
    """A simulation that is nothing but a clock; its devices count what is done to them."""

    def __init__(self) -> None:
        self.time = 0.0
        self.arm = CountingArm(self)
        self.gripper = CountingGripper()

    def advance(self, dt: float) -> None:
        self.time += dt


class CountingArm(IdealArm):
    def __init__(self, sim: FakeSim) -> None:
        super().__init__()
        self.sim = sim
        self.reads = 0

    def read_state(self) -> JointState:
        self.reads += 1
        return super().read_state()

    def send_setpoint(self, position, velocity, acceleration) -> None:
        super().send_setpoint(position, velocity, acceleration)
        self.sim.advance(0.004)  # a simulated arm advances one control period per setpoint


class CountingGripper(IdealGripper):
    def __init__(self) -> None:
        super().__init__()
        self.reads = 0

    def read(self) -> GripperReading:
        self.reads += 1
        return super().read()


@dataclass
class Lockstep:
    sim: FakeSim
    emulator: FirmwareEmulator
    clock: SimulatedClock
    arm: LockstepArm
    gripper: LockstepGripper


@pytest.fixture
def lockstep() -> Iterator[Lockstep]:
    sim = FakeSim()
    emu = FirmwareEmulator(sim.arm, sim.gripper, advance=sim.advance, sim_time=lambda: sim.time,
                           limits=LIMITS, lockstep=True)
    with emu, SerialLink(emu.device_path) as link:
        clock = SimulatedClock(link)
        yield Lockstep(sim, emu, clock, LockstepArm(SerialArm(link, ARM, MOTION), clock),
                       LockstepGripper(SerialGripper(link), clock))


def test_sim_step_messages_round_trip() -> None:
    for msg in (SimStep(0.0125, 0x05), SimTime(7, 12.345678901234)):
        frame = decode_frame(encode_frame(msg, 3)[:-1])
        assert frame.message == msg and frame.seq == 3


def test_lockstep_time_advances_only_through_what_the_host_sends(lockstep: Lockstep) -> None:
    s, clock = lockstep.sim, lockstep.clock
    assert isinstance(lockstep.arm, Arm) and isinstance(lockstep.gripper, Gripper)
    lockstep.arm.enable()
    lockstep.arm.home()
    assert clock.clock() == s.time == 0.0
    clock.sleep(0.25)
    assert s.time == clock.now == 0.25
    time.sleep(0.15)  # wall time passes, periodic telemetry goes out: the sim stands still
    assert s.time == 0.25
    assert s.arm.reads == 0 and s.gripper.reads == 0  # nothing was read without a request
    state = lockstep.arm.read_state()
    assert s.arm.reads == 1 and state.enabled and state.homed
    for _ in range(20):
        lockstep.arm.send_setpoint(np.array(ARM.home), ZERO, ZERO)
    # the reply comes after every setpoint sent before it has been applied
    assert clock.clock() == pytest.approx(0.25 + 20 * 0.004)
    assert lockstep.emulator.setpoints_applied == 20
    steps = clock.steps
    assert clock.clock() == clock.now and clock.steps == steps  # nothing sent: no question
    reading = lockstep.gripper.read()
    assert s.gripper.reads == 1 and reading.finger_opening == pytest.approx(1.0)
    assert s.arm.reads == 1
    time.sleep(0.1)  # the periodic telemetry repeats the samples
    assert lockstep.arm.driver.read_state().enabled and s.arm.reads == 1


def test_sim_step_is_refused_by_firmware_not_in_lockstep() -> None:
    with FirmwareEmulator(IdealArm(), IdealGripper(), limits=LIMITS) as emu, \
            SerialLink(emu.device_path) as link:
        with pytest.raises(CommandRefused, match="lockstep") as exc:
            SimulatedClock(link).step()
        assert exc.value.code == NakCode.UNSUPPORTED


def test_lockstep_needs_a_simulation() -> None:
    with pytest.raises(ValueError, match="lockstep"):
        FirmwareEmulator(IdealArm(), lockstep=True)


# ----- the serial backend -----------------------------------------------------------------


class FakeRealSense:
    """Stands in for ``drivers.realsense.RealSenseCamera``."""

    opened: ClassVar[list[dict[str, Any]]] = []

    def __init__(self, config=None, serial_number=None, **_: Any) -> None:
        FakeRealSense.opened.append({"serial_number": serial_number})
        self.closed = False

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return CameraIntrinsics(4, 3, 3.0, 3.0, 2.0, 1.5)

    def capture(self) -> RGBDFrame:
        return RGBDFrame(np.zeros((3, 4, 3), np.uint8), np.ones((3, 4), np.float32),
                         self.intrinsics, time.monotonic())

    def close(self) -> None:
        self.closed = True


@pytest.fixture
def fake_realsense(monkeypatch: pytest.MonkeyPatch) -> type[FakeRealSense]:
    import drivers.realsense

    FakeRealSense.opened = []
    monkeypatch.setattr(drivers.realsense, "RealSenseCamera", FakeRealSense)
    return FakeRealSense


def test_serial_backend_opens_the_configured_port(fake_realsense: type[FakeRealSense]) -> None:
    assert "serial" in app.backend_names() and "hil" in app.backend_names()
    assert app.load_backend("serial").create is create
    assert app.load_backend("hil").create is create_hil
    assert app.load_backend("hil").simulated and not app.load_backend("serial").simulated
    with FirmwareEmulator(IdealArm(), IdealGripper(), limits=LIMITS) as emu:
        cfg = config_from_mapping(
            {"serial": {"arm_port": emu.device_path, "camera_serial": "8273"}})
        devices = create(cfg)
        try:
            assert isinstance(devices.arm, SerialArm) and isinstance(devices.gripper,
                                                                     SerialGripper)
            assert devices.name == f"serial:{emu.device_path}"
            assert devices.clock is time.monotonic and devices.sleep is time.sleep
            (link,) = devices.extra["links"]  # arm and gripper share the port: one link
            devices.arm.enable()
            devices.arm.home()
            assert wait_for(lambda: devices.arm.read_state().homed)
            assert devices.gripper.read().finger_opening == pytest.approx(1.0)
            assert fake_realsense.opened == [{"serial_number": "8273"}]
            assert devices.camera.capture().depth.shape == (3, 4)
            from sim_drivers.params import CameraMount

            nominal = CameraMount().camera_to_arm()  # the same robot's mount in simulation
            np.testing.assert_allclose(devices.camera_to_arm.matrix, nominal.matrix)
        finally:
            devices.close()
        assert not link.connected and devices.camera.closed
        devices.close()  # idempotent


def test_serial_backend_port_option_overrides_the_config(
    fake_realsense: type[FakeRealSense],
) -> None:
    with FirmwareEmulator(IdealArm(), IdealGripper(), limits=LIMITS) as emu:
        cfg = config_from_mapping({"serial": {"arm_port": "/nonexistent/tty"}})
        devices = app.load_backend("serial")(cfg, port=emu.device_path, seed=3)
        devices.close()
        assert devices.name == f"serial:{emu.device_path}"


def test_serial_backend_errors_name_the_key(fake_realsense: type[FakeRealSense]) -> None:
    with pytest.raises(ConfigError, match=r"serial\.arm_port: no serial port for the arm"):
        create(Config())
    with pytest.raises(ConfigError, match=r"serial\.arm_port: cannot talk to '/nonexistent/t"):
        create(Config(), port="/nonexistent/tty")
    with FirmwareEmulator(IdealArm(), IdealGripper(), limits=LIMITS) as emu:
        cfg = config_from_mapping({"serial": {"gripper_port": "/nonexistent/grip"}})
        with pytest.raises(ConfigError, match=r"serial\.gripper_port: cannot talk"):
            create(cfg, port=emu.device_path)
    with pytest.raises(ConfigError, match=r"serial\.heartbeat_timeout: must be >= 0\.1"):
        config_from_mapping({"serial": {"heartbeat_timeout": 0.05}})


def test_serial_backend_without_pyrealsense2(
    capsys: pytest.CaptureFixture[str], restore_logging: None
) -> None:
    if importlib.util.find_spec("pyrealsense2") is not None:
        pytest.skip("pyrealsense2 is installed")
    with pytest.raises(ConfigError, match=r"camera: .*pip install pyrealsense2"):
        create(Config(), port="/nonexistent/tty")
    assert main(["run", "--backend", "serial", "--port", "/nonexistent/tty"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("harvester: error: serial backend: camera:") and "\n" not in err


# ----- whole harvests over the serial drivers (slow) ------------------------------------------


def float32_wire(config: Config, **options: Any):
    """The ``sim`` backend seen through the numbers of the wire protocol: setpoints rounded
    to float32 towards the inside of the limits (as ``SerialArm`` sends them), telemetry
    rounded to float32 (as the firmware sends it). No wire, no threads, no link."""
    from sim_drivers.backend import create as create_sim

    devices = create_sim(config, **options)
    arm, gripper = devices.arm, devices.gripper
    limits = SerialArm(None, config.arm, config.motion)  # type: ignore[arg-type]

    def f32(x: Any) -> np.ndarray:
        return np.asarray(x, dtype=float).astype(np.float32).astype(float)

    class Float32Arm:
        def enable(self) -> None:
            arm.enable()

        def disable(self) -> None:
            arm.disable()

        def home(self) -> None:
            arm.home()

        def stop(self) -> None:
            arm.stop()

        def read_state(self) -> JointState:
            s = arm.read_state()
            return dataclasses.replace(s, position=f32(s.position), velocity=f32(s.velocity))

        def send_setpoint(self, position, velocity, acceleration) -> None:
            arm.send_setpoint(*limits.check_setpoint(position, velocity, acceleration))

    class Float32Gripper:
        def open(self) -> None:
            gripper.open()

        def close(self, opening: float = 0.0) -> None:
            gripper.close(opening)

        def cut(self) -> None:
            gripper.cut()

        def store(self) -> None:
            gripper.store()

        def unload(self) -> None:
            gripper.unload()

        def read(self) -> GripperReading:
            r = gripper.read()
            offset = f32(r.berry_offset) if r.berry_present else np.zeros(2)
            return dataclasses.replace(r, ir=f32(r.ir), berry_offset=offset,
                                       finger_opening=float(f32(r.finger_opening)))

    return dataclasses.replace(devices, arm=Float32Arm(), gripper=Float32Gripper(),
                               name=f"sim-float32:{options.get('cultivar')}:{options.get('seed')}")


@dataclass
class Harvest:
    summary: dict[str, Any]
    results: list[Any]  # AttemptSummary
    records: list[AttemptRecord]
    cuts: list[tuple[int, ...]]  # berry ids cut, per cut
    extra: dict[str, Any]


def _config(attempts: int) -> Config:
    c = Config()
    return dataclasses.replace(c, harvest=dataclasses.replace(c.harvest, max_attempts=attempts))


def harvest(backend: str, seed: int, attempts: int, db: Path, **options: Any) -> Harvest:
    seen: dict[str, Any] = {}

    def on_enter(state: str, ctx: Any) -> None:
        seen.setdefault("ctx", ctx)

    load = app.load_backend
    try:
        if backend == "sim-float32":
            app.load_backend = lambda name: float32_wire  # type: ignore[assignment]
        summary = app.run_harvest(_config(attempts), backend=backend, db=db, on_enter=on_enter,
                                  options={"seed": seed, "cultivar": "malling_centenary"}
                                  | options)
    finally:
        app.load_backend = load  # type: ignore[assignment]
    ctx = seen["ctx"]
    robot = ctx.devices.simulator
    with AttemptStore(db) as store:
        records = store.attempts(summary["run_id"])
    return Harvest(summary, ctx.results, records, [ids for _, ids in robot.gripper.cut_log],
                   ctx.devices.extra)


def outcomes(h: Harvest) -> list[tuple[Any, ...]]:
    """Per attempt: success, failure reason and stage, the outcome of every stage."""
    return [(r.success, r.failure_reason, r.failure_stage,
             {k: v.value for k, v in sorted(r.stages.items())}) for r in h.results]


def record_fields(records: list[AttemptRecord]) -> list[dict[str, Any]]:
    """Everything an attempt record holds but its ids and wall-clock timestamps."""
    return [{"target": r.target, "outcome": r.outcome, "failure_reason": r.failure_reason,
             "failure_stage": r.failure_stage, "manipulation_time_s": r.manipulation_time_s,
             "occupancy": r.occupancy, "plan": r.plan, "stages": r.stages} for r in records]


@pytest.mark.slow
# malling seeds whose first attempt is not on a knife's edge (on simulator version 5 the
# wire's float32 rounding tips seed 0's: a pick over the simulated drivers, the fingers
# stopped over serial; on versions 4 and 5 several seeds' attempt times differ by about
# 0.17 s, one wait more or less)
@pytest.mark.parametrize("seed", [1, 4])
def test_hil_harvest_ends_as_on_the_simulated_drivers(tmp_path: Path, seed: int) -> None:
    """One attempt: the same outcome, stage outcomes, target and cut berries over the
    serial drivers and emulated firmware as over the simulated drivers. (Over several
    attempts the float32 rounding of the wire, amplified by the contact physics, can make a
    later attempt end differently: the next test shows it is the only difference.)"""
    sim = harvest("sim", seed, 1, tmp_path / "sim.db")
    hil = harvest("hil", seed, 1, tmp_path / "hil.db")
    assert len(sim.results) == 1 and hil.summary["final_state"] == "done"
    assert outcomes(hil) == outcomes(sim)
    assert hil.cuts == sim.cuts
    for a, b in zip(hil.results, sim.results, strict=True):
        np.testing.assert_allclose(a.target_centre, b.target_centre, atol=1e-3)
        assert a.manipulation_time_s == pytest.approx(b.manipulation_time_s, abs=0.1)
    counts = ("attempts", "successes", "stages", "failure_reasons", "final_state")
    assert {k: hil.summary[k] for k in counts} == {k: sim.summary[k] for k in counts}
    # and it did run over the wire, with nothing going wrong there
    emu, link = hil.extra["emulator"], hil.extra["link"]
    assert emu.received["SETPOINT"] > 1000 and emu.received["SIM_STEP"] > 1000
    assert emu.violations == [] and link.stats.timeouts == 0 and link.stats.disconnects == 0
    closed_at = hil.extra["closed_at"]
    assert [r.reason for r in emu.fault_log if r.time < closed_at] == []
    assert emu.safe()  # once the host left, the watchdog stopped the arm


@pytest.fixture
def restore_logging() -> Iterator[None]:
    """The CLI points structlog at the (captured) stderr of the moment; put it back."""
    saved = structlog.get_config()
    yield
    structlog.configure(**saved)


@pytest.mark.slow
def test_hil_run_records_exactly_the_simulated_drivers_through_a_float32_wire(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], restore_logging: None
) -> None:
    """``harvester run --backend hil``, two attempts, records bit for bit (times included)
    what the simulated drivers record when their numbers pass through float32 as on the
    wire. So the lockstep time model adds nothing, and float32 rounding is the one
    difference from the plain simulated drivers."""
    cfg = tmp_path / "two.toml"
    cfg.write_text("[harvest]\nmax_attempts = 2\n")
    db = tmp_path / "hil.db"
    argv = ["--config", str(cfg), "run", "--backend", "hil", "--seed", "0", "--cultivar",
            "malling_centenary", "--json", "--db", str(db)]
    assert main(argv) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["backend"] == "hil:malling_centenary:0" and summary["attempts"] == 2
    with AttemptStore(db) as store:
        hil = store.attempts()
    ref = harvest("sim-float32", 0, 2, tmp_path / "f32.db")
    assert len(hil) == 2
    assert record_fields(hil) == record_fields(ref.records)


# ----- the fault campaign over a whole harvest (slow) ------------------------------------------


def _campaign_module() -> Any:
    spec = importlib.util.spec_from_file_location(
        "fault_campaign", REPO / "benchmarks" / "fault_campaign.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
def test_fault_campaign_over_a_whole_harvest(tmp_path: Path) -> None:
    """Bit errors 1e-4, 1 % dropped frames, a 200 ms stall and one unplug during the
    upward zig-zag: nothing outside the limits reaches the firmware, the fault ends in a
    safe state with its reason in the attempt database, the run completes and no attempt
    is missing."""
    campaign = _campaign_module()
    row = campaign.campaign_run(0, tmp_path / "campaign.db", seed=1, attempts=1,
                                stall_rate=0.0, stall_at=(1.0,),
                                unplug_state="separate.upward_zigzag", unplug_occurrence=1,
                                unplug_delay=0.2)
    raw = row["_"]
    emu, link, robot, summary = raw["emulator"], raw["link"], raw["robot"], raw["summary"]
    # the faults happened
    assert emu.unplugs == 1 and emu.stalls == 1
    assert row["unplug_state"] == "separate.upward_zigzag #1"
    assert emu.decoder.rejected_total > 0 and link.decoder.rejected_total > 0
    assert emu.wire_in.frames_dropped > 0 and emu.wire_out.frames_dropped > 0
    assert link.stats.retransmissions > 0 and link.stats.disconnects == 1
    # nothing outside the limits reached the firmware or the drives
    assert emu.violations == [] and robot.arm.fault is None
    # the unplug ended the run in the fault state, the attempt recorded with its reason
    assert summary["final_state"] == "fault" and "LinkClosed" in summary["fault"]
    (record,) = raw["records"]
    assert record.outcome.value == "failure" and record.failure_reason == "driver_fault"
    assert record.stages["whole"].outcome.value == "failure"
    assert summary["attempts"] == 1 and row["unfinished"] == 0
    # safe: the firmware's watchdog stopped the arm the host could no longer reach
    watchdog = row["firmware_faults"] + row["firmware_faults_after_close"]
    assert "host_heartbeat_lost" in watchdog and emu.safe()
    assert row["at_rest"] and row["ok"]
    assert "| 0 |" in campaign.table([row])
