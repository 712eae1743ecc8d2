"""MAVSDK (the `mavsdk` 4.x wheel: a ctypes binding of the C++ library, in-process, offline)
as a ground station on the in-repo SITL's gcs link, in both autopilot modes:

- discovery: an autopilot system with the gimbal component, connected, the right autopilot type;
- `info.get_version` (AUTOPILOT_VERSION);
- `param`: a float and an int parameter, a float set and read back;
- telemetry: position and home at the configured home, disarmed, the boot flight mode, landed
  state ON_GROUND, and every health flag true once the vehicle is ready (after arm_delay_s);
- arm, then `set_takeoff_altitude` + `takeoff`: the vehicle climbs to that altitude, in air;
- gimbal (protocol v2): exactly one gimbal listed, primary control taken and released,
  `set_angles` read back from the gimbal's attitude.

mavsdk 4.x has no mavsdk_server: the library runs inside this process and opens the only
socket it needs (udpout to the SITL's gcs udpin, on an OS-chosen port). Every test starts
its own SITL (no service: the autopilot link goes to a sink) and its own Mavsdk instance,
every await is bounded by asyncio.wait_for, the whole test body by TEST_TIMEOUT_S, and both
are torn down in `finally` whatever happened. Findings on what MAVSDK needs from the SITL:
/work/notes/clients.md.
"""
import asyncio
import concurrent.futures
import contextlib
import math
import threading
import time

import pytest

from harness import SitlOnly

mavsdk = pytest.importorskip("mavsdk", reason="mavsdk not installed: run scripts/setup-venv.sh")
from mavsdk.asyncio import Autopilot, ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.gimbal import (  # noqa: E402
    ControlMode, GimbalAsync, GimbalMode, SendMode)
from mavsdk.asyncio.plugins.info import InfoAsync  # noqa: E402
from mavsdk.asyncio.plugins.param import ParamAsync  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import (  # noqa: E402
    FlightMode, LandedState, TelemetryAsync)

MODES = ("ardupilot", "px4")
SPEEDUP = 4.0
# Sim seconds before arming is allowed: short, but long enough that "not ready" is visible.
ARM_DELAY_S = 2.0
HOME = (45.4064, 11.8768, 12.0)  # lat, lon deg, alt m AMSL (config/sitl.toml's)
SITL_CONFIG = {"vehicle": {"arm_delay_s": ARM_DELAY_S},
               "home": {"lat_deg": HOME[0], "lon_deg": HOME[1], "alt_m": HOME[2]}}
TEST_TIMEOUT_S = 40.0  # wall clock, per test
STEP_S = 8.0  # default bound of one await

# Per autopilot: the boot flight mode, a float parameter to read and set (value to set), an
# int parameter and its expected value.
EXPECT = {
    "ardupilot": {"autopilot": Autopilot.ARDUPILOT, "boot_mode": FlightMode.STABILIZED,
                  "float": ("WPNAV_SPEED", 750.0), "int": ("FRAME_CLASS", 1)},
    "px4": {"autopilot": Autopilot.PX4, "boot_mode": FlightMode.MANUAL,
            "float": ("MPC_XY_VEL_MAX", 8.0), "int": ("MAV_SYS_ID", 1)},
}


async def bounded(awaitable, what: str, timeout: float = STEP_S):
    """`await awaitable` within `timeout` s, failing with `what` otherwise."""
    try:
        return await asyncio.wait_for(awaitable, timeout)
    except asyncio.TimeoutError:
        raise AssertionError(f"timed out after {timeout:.1f} s: {what}") from None


async def first(subscription, what: str, predicate=lambda _: True, timeout: float = STEP_S):
    """The first item of the async generator `subscription` matching `predicate` within
    `timeout` s (the last one seen is in the failure message); always unsubscribes."""
    last = []

    async def scan():
        async for item in subscription:
            last[:] = [item]
            if predicate(item):
                return item

    try:
        return await asyncio.wait_for(scan(), timeout)
    except asyncio.TimeoutError:
        seen = vars(last[0]) if last and hasattr(last[0], "__dict__") else last
        raise AssertionError(f"timed out after {timeout:.1f} s: {what} (last: {seen})") from None
    finally:
        await subscription.aclose()


async def poll(call, what: str, ok=lambda _: True, timeout: float = STEP_S, period=0.2):
    """Call the coroutine function `call` until it returns a value `ok` accepts (exceptions
    count as not yet), within `timeout` s; the last result or error is in the failure."""
    deadline = time.monotonic() + timeout
    last = None
    while True:
        try:
            value = await asyncio.wait_for(call(), max(0.1, deadline - time.monotonic()))
            if ok(value):
                return value
            last = value
        except asyncio.TimeoutError:
            last = "call timed out"
        except Exception as e:  # noqa: BLE001 (MAVSDK raises its own error types)
            last = e
        if time.monotonic() >= deadline:
            raise AssertionError(f"timed out after {timeout:.1f} s: {what} (last: {last!r})")
        await asyncio.sleep(period)


class DaemonExecutor(concurrent.futures.ThreadPoolExecutor):
    """The event loop's executor for MAVSDK's blocking calls: one daemon thread per call, with
    the calls in flight tracked. A call cut short by asyncio.wait_for keeps running in C until
    MAVSDK's own timeout ends it, and one still running when its Mavsdk is destroyed never
    returns; so teardown first waits (bounded) for the calls in flight, and a stuck one can
    neither hang asyncio.run's executor shutdown nor the interpreter's exit."""

    def __init__(self):
        super().__init__(max_workers=1)  # (asyncio wants this type; its pool stays unused)
        self._pending = set()
        self._lock = threading.Lock()

    def submit(self, fn, /, *args, **kwargs):
        future = concurrent.futures.Future()

        def work():
            if future.set_running_or_notify_cancel():
                try:
                    future.set_result(fn(*args, **kwargs))
                except BaseException as e:  # noqa: BLE001 (handed to the awaiting side)
                    future.set_exception(e)
            with self._lock:
                self._pending.discard(future)

        with self._lock:
            self._pending.add(future)
        threading.Thread(target=work, name="mavsdk-call", daemon=True).start()
        return future

    def wait_idle(self, timeout: float) -> int:
        """Wait up to `timeout` s for the calls in flight; returns how many still run."""
        with self._lock:
            pending = list(self._pending)
        _, not_done = concurrent.futures.wait(pending, timeout=timeout)
        return len(not_done)

    def shutdown(self, wait=True, *, cancel_futures=False):
        if wait:
            self.wait_idle(1.0)
        super().shutdown(wait=False)


class Client:
    """One Mavsdk instance connected to one SITL, with the plugins the tests use."""

    def __init__(self, sitl: SitlOnly, mav: Mavsdk, system):
        self.sitl = sitl
        self.mav = mav
        self.system = system
        self.action = ActionAsync(system)
        self.gimbal = GimbalAsync(system)
        self.info = InfoAsync(system)
        self.param = ParamAsync(system)
        self.telemetry = TelemetryAsync(system)


@contextlib.asynccontextmanager
async def connected(bin_dir, work_dir, autopilot: str, sitl=None, speedup=SPEEDUP):
    """A fresh SITL and a Mavsdk ground station on its gcs link, discovered; both torn down
    on exit (the plugins and Mavsdk first, then the SITL process)."""
    sim = SitlOnly(bin_dir, work_dir, autopilot=autopilot, speedup=speedup,
                   sitl=sitl or SITL_CONFIG)
    executor = DaemonExecutor()
    asyncio.get_running_loop().set_default_executor(executor)
    mav = None
    client = None
    try:
        sim.start()
        mav = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        await bounded(mav.add_any_connection(f"udpout://127.0.0.1:{sim.gcs_port}"),
                      "add_any_connection")
        system = await bounded(mav.first_autopilot(5.0), "first_autopilot", 6.0)
        assert system is not None, f"no autopilot discovered\n{sim.describe()}"
        client = Client(sim, mav, system)
        yield client
    except BaseException:
        print(sim.describe())
        raise
    finally:
        # MAVSDK's calls still in flight (cut short by a timeout) end on MAVSDK's own timeouts
        # (a few s) as long as the instance lives: wait for them, then destroy. One that does
        # not end leaks the instance (its thread is a daemon) rather than hang the run.
        stuck = executor.wait_idle(10.0)
        if stuck:
            print(f"{stuck} MAVSDK call(s) still blocked after 10 s: Mavsdk not destroyed")
        else:
            if client is not None:
                for plugin in (client.action, client.gimbal, client.info, client.param,
                               client.telemetry):
                    plugin.destroy()
            if mav is not None:
                mav.destroy()
        sim.close()


def run(test_body, bin_dir, tmp_path, autopilot, **options):
    """Run `test_body(client)` on a fresh connection, bounded by TEST_TIMEOUT_S."""

    async def main():
        async with connected(bin_dir, tmp_path / "sitl", autopilot, **options) as client:
            await test_body(client)

    async def bounded_main():
        await bounded(main(), f"the whole test ({autopilot})", TEST_TIMEOUT_S)

    asyncio.run(bounded_main())


async def wait_ready(c: Client, timeout: float = 10.0):
    """Every health flag true (the SITL past arm_delay_s, HOME_POSITION received)."""
    return await first(c.telemetry.subscribe_health(), "every health flag true",
                       lambda h: all(vars(h).values()), timeout)


@pytest.mark.parametrize("autopilot", MODES)
def test_discovery(bin_dir, tmp_path, autopilot):
    """System discovery on the gcs link: connected, an autopilot of the right type, the gimbal
    component seen, a multicopter."""

    async def body(c: Client):
        assert await c.system.has_autopilot()
        # (is_connected_state() yields changes only: it was connected before we asked.)
        assert await poll(c.system.is_connected, "is_connected", lambda v: v is True, 5.0)
        assert await c.system.get_system_id() == 1
        # Known from the autopilot's HEARTBEAT (discovery may come first, from another message).
        await poll(c.system.autopilot_type, "autopilot type from the HEARTBEAT",
                   lambda a: a == EXPECT[autopilot]["autopilot"], 3.0)
        assert await c.system.has_gimbal(), await c.system.component_ids()
        ids = await bounded(c.system.component_ids(), "component_ids")
        assert {1, 154} <= set(ids), ids
        assert (await c.system.vehicle_type()).name == "MULTICOPTER"

    run(body, bin_dir, tmp_path, autopilot)


@pytest.mark.parametrize("autopilot", MODES)
def test_info_version(bin_dir, tmp_path, autopilot):
    """`info.get_version` succeeds (AUTOPILOT_VERSION requested at connect) with a version."""

    async def body(c: Client):
        version = await poll(c.info.get_version, "info.get_version", timeout=8.0)
        numbers = (version.flight_sw_major, version.flight_sw_minor, version.flight_sw_patch)
        assert any(numbers), f"flight software version 0.0.0: {vars(version)}"

    run(body, bin_dir, tmp_path, autopilot)


@pytest.mark.parametrize("autopilot", MODES)
def test_param_get_set(bin_dir, tmp_path, autopilot):
    """The parameter protocol: a float (the horizontal speed limit) and an int parameter read;
    the float set to a new value and read back."""
    name, new_value = EXPECT[autopilot]["float"]
    int_name, int_value = EXPECT[autopilot]["int"]

    async def body(c: Client):
        value = await bounded(c.param.get_param_float(name), f"get_param_float({name})")
        assert math.isfinite(value) and value > 0, (name, value)
        assert await bounded(c.param.get_param_int(int_name),
                             f"get_param_int({int_name})") == int_value
        await bounded(c.param.set_param_float(name, new_value), f"set_param_float({name})")
        again = await bounded(c.param.get_param_float(name), f"get_param_float({name}) again")
        assert again == pytest.approx(new_value), (name, value, again)

    run(body, bin_dir, tmp_path, autopilot)


@pytest.mark.parametrize("autopilot", MODES)
def test_telemetry_on_the_ground(bin_dir, tmp_path, autopilot):
    """Position and home at the configured home, disarmed, the boot flight mode, on the
    ground, and every health flag true once the vehicle is ready."""

    async def body(c: Client):
        t = c.telemetry
        pos = await first(t.subscribe_position(), "a position",
                          lambda p: math.isfinite(p.latitude_deg))
        assert pos.latitude_deg == pytest.approx(HOME[0], abs=1e-5), vars(pos)
        assert pos.longitude_deg == pytest.approx(HOME[1], abs=1e-5), vars(pos)
        assert pos.absolute_altitude_m == pytest.approx(HOME[2], abs=0.5), vars(pos)
        assert abs(pos.relative_altitude_m) < 0.5, vars(pos)
        assert await first(t.subscribe_armed(), "armed state") is False
        assert await first(t.subscribe_flight_mode(), "flight mode",
                           lambda m: m != FlightMode.UNKNOWN) == EXPECT[autopilot]["boot_mode"]
        landed = await first(t.subscribe_landed_state(), "landed state ON_GROUND",
                             lambda s: s == LandedState.ON_GROUND)
        assert landed == LandedState.ON_GROUND
        assert await first(t.subscribe_in_air(), "in_air") is False
        home = await first(t.subscribe_home(), "home position",
                           lambda h: math.isfinite(h.latitude_deg), 8.0)
        assert home.latitude_deg == pytest.approx(HOME[0], abs=1e-5), vars(home)
        assert home.longitude_deg == pytest.approx(HOME[1], abs=1e-5), vars(home)
        assert home.absolute_altitude_m == pytest.approx(HOME[2], abs=0.5), vars(home)
        health = await wait_ready(c)
        assert all(vars(health).values()), vars(health)
        assert await first(t.subscribe_health_all_ok(), "health_all_ok") is True

    run(body, bin_dir, tmp_path, autopilot)


@pytest.mark.parametrize("autopilot", MODES)
def test_arm_and_takeoff(bin_dir, tmp_path, autopilot):
    """Once ready: arm, set the take-off altitude, take off; the vehicle is armed, in air and
    levels off at that altitude (PX4: MIS_TAKEOFF_ALT over the parameter protocol; ArduPilot:
    GUIDED then NAV_TAKEOFF with the altitude)."""
    altitude_m = 5.0

    async def body(c: Client):
        await wait_ready(c)
        await bounded(c.action.arm(), "action.arm")
        assert await first(c.telemetry.subscribe_armed(), "armed", lambda a: a is True, 3.0)
        await bounded(c.action.set_takeoff_altitude(altitude_m), "set_takeoff_altitude")
        assert await bounded(c.action.get_takeoff_altitude(),
                             "get_takeoff_altitude") == pytest.approx(altitude_m)
        await bounded(c.action.takeoff(), "action.takeoff")
        await first(c.telemetry.subscribe_landed_state(), "landed state IN_AIR",
                    lambda s: s in (LandedState.IN_AIR, LandedState.TAKING_OFF), 5.0)
        await first(c.telemetry.subscribe_position(), f"relative altitude {altitude_m} m",
                    lambda p: p.relative_altitude_m >= altitude_m - 0.3, 10.0)
        # It levels off there (sim time: 2 s at SPEEDUP).
        await asyncio.sleep(2.0 / SPEEDUP)
        pos = await first(c.telemetry.subscribe_position(), "a position after the climb")
        assert altitude_m - 0.5 <= pos.relative_altitude_m <= altitude_m + 1.0, vars(pos)
        assert await first(c.telemetry.subscribe_landed_state(), "landed state") == \
            LandedState.IN_AIR
        assert await first(c.telemetry.subscribe_armed(), "still armed") is True

    run(body, bin_dir, tmp_path, autopilot)


def angle_error_deg(a: float, b: float) -> float:
    return abs((a - b + 180.0) % 360.0 - 180.0)


@pytest.mark.parametrize("autopilot", MODES)
def test_gimbal(bin_dir, tmp_path, autopilot):
    """Gimbal protocol v2: exactly one gimbal (managed by the autopilot), primary control taken
    (the manager's status names us), `set_angles` (DO_GIMBAL_MANAGER_PITCHYAW, then
    GIMBAL_MANAGER_SET_ATTITUDE) read back from the gimbal's attitude within 2 degrees,
    control released."""
    tolerance_deg = 2.0

    async def body(c: Client):
        g = c.gimbal
        listed = await first(g.subscribe_gimbal_list(), "a gimbal in gimbal_list",
                             lambda gl: len(gl.gimbals) >= 1, 10.0)
        # A second one would show up from the device's own heartbeats within a few of them.
        await asyncio.sleep(2.0)
        gimbals = (await bounded(g.gimbal_list(), "gimbal_list")).gimbals
        assert len(gimbals) == 1, [vars(x) for x in gimbals]
        item = gimbals[0]
        assert item.gimbal_manager_component_id == 1, vars(item)
        assert listed.gimbals[0].gimbal_id == item.gimbal_id
        gid = item.gimbal_id

        await bounded(g.take_control(gid, ControlMode.PRIMARY), "take_control(PRIMARY)")
        status = await first(g.subscribe_control_status(), "control status PRIMARY",
                             lambda s: s.control_mode == ControlMode.PRIMARY, 5.0)
        assert (status.sysid_primary_control, status.compid_primary_control) == (245, 190)

        for pitch, yaw, mode in ((-30.0, 20.0, SendMode.ONCE), (-60.0, -15.0, SendMode.STREAM)):
            await bounded(g.set_angles(gid, 0.0, pitch, yaw, GimbalMode.YAW_FOLLOW, mode),
                          f"set_angles({pitch}, {yaw}, {mode.name})")

            def reached(att):
                e = att.euler_angle_forward
                return (att.gimbal_id == gid and math.isfinite(e.pitch_deg)
                        and angle_error_deg(e.pitch_deg, pitch) <= tolerance_deg
                        and angle_error_deg(e.yaw_deg, yaw) <= tolerance_deg)

            att = await first(g.subscribe_attitude(), f"gimbal attitude {pitch}/{yaw}",
                              reached, 5.0)
            assert abs(att.euler_angle_forward.roll_deg) <= tolerance_deg, vars(att)

        await bounded(g.release_control(gid), "release_control")
        await first(g.subscribe_control_status(), "control status NONE",
                    lambda s: s.control_mode == ControlMode.NONE, 5.0)

    run(body, bin_dir, tmp_path, autopilot)
