"""The planner worker process behind a pipe, and the config wiring of the decision energy."""

from __future__ import annotations

import asyncio
import math
import time

import pytest

import config
from flightmodel.params import FlightModelParams
from service.daemon import runner
from service.daemon.capture import PipelineSettings
from service.daemon.settings import DaemonSettings
from service.daemon.worker import ProcessPlanner, WorkerDied


def test_worker_answers_raises_discards_cancelled_answers_and_stops():
    async def scenario(planner: ProcessPlanner):
        await planner.start()
        assert await planner._call(math.sqrt, 9.0) == 3.0
        with pytest.raises(ValueError, match="math domain"):
            await planner._call(math.sqrt, -1.0)  # the worker's exception, re-raised here
        with pytest.raises(asyncio.TimeoutError):
            await asyncio.wait_for(planner._call(time.sleep, 0.3), 0.05)
        # the cancelled call's answer is still in the pipe: the next call must skip it
        assert await planner._call(math.hypot, 3.0, 4.0) == 5.0
        return planner._process

    planner = ProcessPlanner(None, None, PipelineSettings(), warm_up=False)
    try:
        process = asyncio.run(scenario(planner))
    finally:
        planner.close()
    assert not process.is_alive() and process.exitcode == 0

    async def after_close():
        await planner._call(math.sqrt, 4.0)

    with pytest.raises(WorkerDied):
        asyncio.run(after_close())


def test_a_dead_worker_is_reported_not_waited_for():
    async def scenario(planner: ProcessPlanner):
        await planner.start()
        planner._process.kill()
        await planner._call(math.sqrt, 4.0)

    planner = ProcessPlanner(None, None, PipelineSettings(), warm_up=False)
    try:
        with pytest.raises(WorkerDied, match="exited"):
            asyncio.run(asyncio.wait_for(scenario(planner), 30.0))
    finally:
        planner.close()


@pytest.mark.parametrize("order", [1, 2])
def test_daemon_decision_energy_uses_the_configured_smoothness_order(order):
    # The daemon once dropped planning.decision_smoothness_order and scored with second differences.
    cfg = config.load(overrides={"planning.decision_smoothness_order": order})
    pipe = runner.pipeline_settings(cfg, DaemonSettings.from_config(cfg))
    assert pipe.uncertainty.weights.smoothness_order == order
    assert pipe.uncertainty.weights.projection == pytest.approx(cfg.get_key("fusion.decision_weights.projection"))


def test_worker_niceness_is_a_checked_setting():
    assert DaemonSettings.from_config(config.load()).loop.worker_niceness == 0
    with pytest.raises(config.ConfigError, match="daemon.worker_niceness"):
        config.load(overrides={"daemon.worker_niceness": 25})


def test_flight_model_predicts_with_the_envelopes_vertical_limits():
    cfg = config.load(overrides={"safety.max_descent_speed_m_s": 0.8, "safety.max_climb_speed_m_s": 1.5})
    params = runner.flight_params(DaemonSettings.from_config(cfg))
    assert (params.max_descent_m_s, params.max_climb_m_s) == (0.8, 1.5)
    loose = runner.flight_params(DaemonSettings.from_config(config.load(overrides={"safety.max_descent_speed_m_s": 5.0})))
    assert loose.max_descent_m_s == FlightModelParams().max_descent_m_s  # the autopilot's own limit binds


def test_a_gimbal_makes_the_planner_score_candidates_with_their_aimed_pitch(tmp_path):
    from flightmodel.params import FlightModelParams
    from service.daemon.app import Daemon
    from service.daemon.clock import RealClock
    from service.daemon.io import MemoryInputs, MemoryOutputs

    class Vehicle:
        async def connect(self, timeout_s):
            pass

        def state(self):
            return object()

        async def get_param_float(self, name):
            return 1.0  # COM_OF_LOSS_T, s

        async def has_gimbal(self):
            return True

    class Planner:
        aimed = False

        def aim_pitch_at_subject(self):
            Planner.aimed = True

        async def start(self):
            assert Planner.aimed  # before the worker starts: its settings travel with the start

    settings = DaemonSettings.from_config(config.load(overrides={"vehicle.gimbal": "auto"}))
    daemon = Daemon(settings, Vehicle(), RealClock(), MemoryInputs(), MemoryOutputs(), planner=Planner(),
                    flight_params=FlightModelParams(), flight_log_path=tmp_path / "flight.csv")
    asyncio.run(daemon._connect())
    daemon.flight_log.close()
    assert Planner.aimed

    planner = ProcessPlanner(None, None, PipelineSettings(fixed_pitch_rad=-0.1), warm_up=False)
    planner.aim_pitch_at_subject()
    assert planner._args[2].fixed_pitch_rad is None
