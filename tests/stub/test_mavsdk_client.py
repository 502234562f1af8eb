"""MAVSDK 4.x (native binding) flies a delivery against a real stub process, real time, real UDP."""

from __future__ import annotations

import asyncio
import statistics
import time

import pytest

from sitl_stub.launch import StubProcess, free_udp_port

mavsdk_asyncio = pytest.importorskip("mavsdk.asyncio")
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.gripper import GripperAsync  # noqa: E402
from mavsdk.asyncio.plugins.offboard import Attitude, OffboardAsync  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import FlightMode, LandedState, TelemetryAsync  # noqa: E402

CONTROL_PERIOD_S = 0.02


class Vehicle:
    """Latest telemetry, kept up to date by subscriptions."""

    def __init__(self, telemetry: TelemetryAsync) -> None:
        self.telemetry = telemetry
        self.pv = None
        self.armed = None
        self.mode = None
        self.landed = None
        self.texts: list[str] = []
        self._tasks: list[asyncio.Task] = []

    def start(self) -> None:
        async def follow(gen, setter):
            async for value in gen:
                setter(value)

        t = self.telemetry
        self._tasks = [
            asyncio.create_task(follow(t.subscribe_position_velocity_ned(), lambda v: setattr(self, "pv", v))),
            asyncio.create_task(follow(t.subscribe_armed(), lambda v: setattr(self, "armed", v))),
            asyncio.create_task(follow(t.subscribe_flight_mode(), lambda v: setattr(self, "mode", v))),
            asyncio.create_task(follow(t.subscribe_landed_state(), lambda v: setattr(self, "landed", v))),
            asyncio.create_task(follow(t.subscribe_status_text(), lambda v: self.texts.append(v.text))),
        ]

    async def stop(self) -> None:
        for task in self._tasks:
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)

    async def until(self, predicate, timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while not predicate():
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out waiting for {what}")
            await asyncio.sleep(0.02)

    @property
    def alt_m(self) -> float:
        return -self.pv.position.down_m


class AltitudeLoop:
    """Thrust-only altitude PID on MAVSDK telemetry, sending attitude setpoints at 50 Hz."""

    def __init__(self, vehicle: Vehicle, offboard: OffboardAsync) -> None:
        self.v = vehicle
        self.offboard = offboard
        self.integral = 0.0

    async def fly(self, alt_ref, duration_s: float, stop=None) -> list[tuple[float, float]]:
        """Fly ``alt_ref(t)`` (or a constant) for ``duration_s``; returns (altitude, thrust) samples."""
        ref = alt_ref if callable(alt_ref) else (lambda _t: alt_ref)
        out = []
        t0 = time.monotonic()
        while (t := time.monotonic() - t0) < duration_s:
            err = ref(t) - self.v.alt_m
            self.integral += err * CONTROL_PERIOD_S
            thrust = 0.5 + 0.25 * err - 0.2 * (-self.v.pv.velocity.down_m_s) + 0.25 * self.integral
            thrust = min(1.0, max(0.0, thrust))
            await self.offboard.set_attitude(Attitude(0.0, 0.0, 0.0, thrust))
            out.append((self.v.alt_m, thrust))
            if stop is not None and stop():
                break
            await asyncio.sleep(CONTROL_PERIOD_S)
        return out


@pytest.mark.slow
async def test_mavsdk_delivery_flight_real_time():
    # GIVEN a real-time stub and MAVSDK listening where it speaks first
    bind, peer = free_udp_port(), free_udp_port()
    async with StubProcess(["--bind", f"127.0.0.1:{bind}", "--connect", f"udpout:127.0.0.1:{peer}", "--seed", "9"]):
        config = Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)
        async with Mavsdk(config) as mavsdk:
            await mavsdk.add_any_connection(f"udpin://0.0.0.0:{peer}")
            system = await mavsdk.first_autopilot(timeout_s=15.0)
            assert system is not None
            v = Vehicle(TelemetryAsync(system))
            v.start()
            action, offboard, gripper = ActionAsync(system), OffboardAsync(system), GripperAsync(system)
            try:
                # THEN it reads position, attitude, armed, flight mode and landed state
                await v.until(lambda: None not in (v.pv, v.armed, v.mode, v.landed), 10, "telemetry")
                assert abs(v.alt_m) < 0.05 and v.armed is False
                assert v.mode == FlightMode.POSCTL and v.landed == LandedState.ON_GROUND
                position = await v.telemetry.position()
                assert position.latitude_deg == pytest.approx(47.397742, abs=1e-5)
                euler = await v.telemetry.attitude_euler()
                assert abs(euler.roll_deg) < 3 and abs(euler.pitch_deg) < 3

                # WHEN it arms, pre-streams a setpoint and starts offboard THEN armed, OFFBOARD
                await action.arm()
                await v.until(lambda: v.armed, 3, "armed")
                await offboard.set_attitude(Attitude(0.0, 0.0, 0.0, 0.0))
                await offboard.start()
                await v.until(lambda: v.mode == FlightMode.OFFBOARD, 3, "OFFBOARD")

                # WHEN it climbs to 1.5 m and hovers on thrust THEN it is there, in the air
                loop = AltitudeLoop(v, offboard)
                await loop.fly(lambda t: min(1.5, 0.2 + 0.5 * t), 4.0)
                for _ in range(10):  # settle (the client runs on a shared, possibly busy machine)
                    hover = await loop.fly(1.5, 1.0)
                    if abs(statistics.mean(a for a, _ in hover) - 1.5) < 0.05:
                        break
                assert statistics.mean(a for a, _ in hover) == pytest.approx(1.5, abs=0.1)
                assert v.landed == LandedState.IN_AIR
                thrust_empty = statistics.mean(t for _, t in hover)

                # WHEN it grabs the box THEN STATUSTEXT says so, it sags, and it needs more thrust
                await gripper.grab(1)
                loaded = await loop.fly(1.5, 5.0)
                assert any("Gripper: grabbing" in t for t in v.texts)
                assert 1.5 - min(a for a, _ in loaded) > 0.03
                thrust_loaded = statistics.mean(t for _, t in loaded[-50:])
                assert thrust_loaded - thrust_empty == pytest.approx(0.5 * 0.5 / 1.2, abs=0.05)

                # WHEN it releases THEN the thrust comes back down
                await gripper.release(1)
                released = await loop.fly(1.5, 4.0)
                assert any("Gripper: releasing" in t for t in v.texts)
                assert statistics.mean(t for _, t in released[-50:]) == pytest.approx(thrust_empty, abs=0.04)

                # WHEN it descends THEN the stub reports it landed
                await loop.fly(lambda t: 1.5 - 0.4 * t, 8.0, stop=lambda: v.landed == LandedState.ON_GROUND)
                await v.until(lambda: v.landed == LandedState.ON_GROUND, 3, "landed")
                await offboard.set_attitude(Attitude(0.0, 0.0, 0.0, 0.0))

                # WHEN it stops offboard and disarms THEN Hold and disarmed, no crash
                await offboard.stop()
                await v.until(lambda: v.mode == FlightMode.HOLD, 3, "HOLD")
                await action.disarm()
                await v.until(lambda: v.armed is False, 3, "disarmed")
                assert not any("Crash" in t for t in v.texts)
            finally:
                await v.stop()


@pytest.mark.slow
async def test_mavsdk_sees_a_plausible_px4_in_the_pickup_scenario():
    # GIVEN a real-time stub in the pickup scenario (ArduPilot-style acks: MAVSDK 4.1's Gripper plugin
    # hangs on PX4's IN_PROGRESS) and MAVSDK listening where it speaks first
    bind, peer = free_udp_port(), free_udp_port()
    async with StubProcess(["--bind", f"127.0.0.1:{bind}", "--connect", f"udpout:127.0.0.1:{peer}", "--seed", "9",
                            "--scenario", "pickup", "--gripper-ack", "ardupilot"]):
        config = Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)
        async with Mavsdk(config) as mavsdk:
            await mavsdk.add_any_connection(f"udpin://0.0.0.0:{peer}")
            system = await mavsdk.first_autopilot(timeout_s=15.0)
            assert system is not None
            v = Vehicle(TelemetryAsync(system))
            v.start()
            action, gripper = ActionAsync(system), GripperAsync(system)
            try:
                # THEN it reads the same PX4 as in the paper's scenario: on the ground, POSCTL, disarmed
                await v.until(lambda: None not in (v.pv, v.armed, v.mode, v.landed), 10, "telemetry")
                assert abs(v.alt_m) < 0.05 and v.armed is False
                assert v.mode == FlightMode.POSCTL and v.landed == LandedState.ON_GROUND
                # WHEN it arms and grabs (nothing in reach on the ground) THEN both are accepted, the
                # gripper says so, and the vehicle stays on the ground: no box weight appears from nowhere
                await action.arm()
                await v.until(lambda: v.armed, 3, "armed")
                await gripper.grab(1)
                await v.until(lambda: any("Gripper: grabbing" in t for t in v.texts), 3, "the grab's STATUSTEXT")
                await gripper.release(1)
                await v.until(lambda: any("Gripper: releasing" in t for t in v.texts), 3, "the release's text")
                await action.disarm()
                await v.until(lambda: v.armed is False, 3, "disarmed")
                assert v.landed == LandedState.ON_GROUND and abs(v.alt_m) < 0.05
                assert not any("Crash" in t for t in v.texts)
            finally:
                await v.stop()
