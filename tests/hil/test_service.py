"""hil.service.Service as the lifecycle of a run: ``with Service(...)`` closes everything (the
recorder finished) however the block ends, and ``run`` shuts the drives down (torque off,
disabled) however the loop or its start-up ended."""
import pytest

from hil.errors import StartupError
from hil.service import Service
from logs.reader import iter_cycles


def spy_shutdown(loop):
    calls = []
    real = loop.shutdown

    def shutdown():
        calls.append(loop.cycles)
        real()

    loop.shutdown = shutdown
    return calls


def test_a_run_starts_runs_shuts_down_and_the_block_closes(embedded_cfg, tmp_path):
    order = []
    with Service(embedded_cfg, tmp_path / "run.mcap") as service:
        shut = spy_shutdown(service.loop)
        summary = service.run(None, hook=lambda loop: loop.cycles >= 40, hook_every=20,
                              ready=lambda: order.append(("ready", service.loop.cycles)),
                              stopping=lambda: order.append(("stopping", service.loop.cycles)))
        assert not service.recorder.closed
    assert summary.cycles == 40 and summary.loop_error is None
    assert order == [("ready", 0), ("stopping", 40)] and shut == [40]
    assert service.recorder.closed and service.writer_counts["cycles"] == 40
    assert [c["cycle"] for c in iter_cycles(tmp_path / "run.mcap")] == list(range(40))


def test_an_exception_in_the_run_still_shuts_down_and_closes(embedded_cfg, tmp_path):
    def ready():
        raise RuntimeError("the operator's console went away")

    with pytest.raises(RuntimeError, match="console went away"):
        with Service(embedded_cfg, tmp_path / "run.mcap") as service:
            shut = spy_shutdown(service.loop)
            service.run(0.5, ready=ready)
    assert shut == [0]  # torque off, drives disabled, before any cycle
    assert service.recorder.closed and service.writer_counts["cycles"] == 0


def test_a_failed_start_up_is_shut_down_and_reported_as_itself(embedded_cfg, tmp_path):
    with Service(embedded_cfg, None) as service:
        loop = service.loop
        shut = spy_shutdown(loop)
        real_startup = loop.startup

        def startup():
            real_startup()  # the drives enabled, then a check after it fails
            raise StartupError("drives did not enable: joint 2: fault")

        loop.startup = startup
        with pytest.raises(StartupError, match="joint 2: fault"):
            service.run(0.5)
        assert shut == [0]

        def failing_shutdown():
            raise OSError("bus gone")

        loop.shutdown = failing_shutdown
        with pytest.raises(StartupError, match="joint 2: fault") as info:
            service.run(0.5)
        assert info.value.__notes__ == ["the shut-down after it failed too (OSError: bus gone)"]
