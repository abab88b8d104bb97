"""harness.cancel: real signals set the token, ``check()`` raises, a second signal aborts; the long loops stop
between blocks.

Oracles: the signals are real (``os.kill`` of this process, from the main thread or a timer thread), the
handlers are compared with ``signal.getsignal`` before and after, and a cancelled loop is checked by counting
what it handed over (whole blocks, exactly up to the cancelling one).
"""

from __future__ import annotations

import os
import signal
import threading
import time

import numpy as np
import pytest

from harness import cli
from harness.cancel import CANCEL_SIGNALS, Cancelled, CancelToken, signals_cancel

#: Wall time a signal handler may take to run after ``os.kill`` of this process, s: it runs at the main
#: thread's next bytecode boundary (far below a millisecond); generous for a loaded CI machine.
HANDLER_LATENCY_S = 0.5
PERIOD_S = 1e-3


def outer_sigterm(signum, frame):
    raise AssertionError("SIGTERM reached the handler outside signals_cancel")


@pytest.fixture(autouse=True)
def known_handlers():
    """Known handlers around each test (pytest may have been started with SIGINT ignored, e.g. in the
    background); restored after."""
    saved = {sig: signal.getsignal(sig) for sig in CANCEL_SIGNALS}
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, outer_sigterm)
    yield {signal.SIGINT: signal.default_int_handler, signal.SIGTERM: outer_sigterm}
    for sig, handler in saved.items():
        signal.signal(sig, handler)


def send(sig: int) -> None:
    """A real signal to this process; returns once the main thread has run the Python handler."""
    os.kill(os.getpid(), sig)
    time.sleep(0.01)  # interrupted by the signal: the handler runs here at the latest


def handlers() -> dict[int, object]:
    return {sig: signal.getsignal(sig) for sig in CANCEL_SIGNALS}


# --------------------------------------------------------------------------- token and handlers


def test_token_first_request_wins_and_check_raises_cancelled():
    token = CancelToken()
    assert not token.requested and token.signum is None
    token.check()  # nothing requested: returns
    token.cancel(signal.SIGTERM)
    token.cancel(signal.SIGINT)  # a later request does not change the cause
    assert token.requested and token.signum == signal.SIGTERM
    with pytest.raises(Cancelled, match="^signal SIGTERM$") as exc:
        token.check()
    assert isinstance(exc.value, KeyboardInterrupt) and exc.value.signum == signal.SIGTERM
    with pytest.raises(Cancelled):  # stays requested
        token.check()


def test_programmatic_cancel_defaults_to_sigint_and_rejects_bad_numbers():
    token = CancelToken()
    token.cancel()
    with pytest.raises(Cancelled, match="signal SIGINT"):
        token.check()
    with pytest.raises(ValueError, match="signum = 0"):
        CancelToken().cancel(0)


@pytest.mark.parametrize("sig", CANCEL_SIGNALS, ids=lambda s: signal.Signals(s).name)
def test_first_signal_sets_the_token_and_raises_nothing(sig, capsys):
    with signals_cancel() as token:
        send(sig)
        assert token.requested and token.signum == sig  # reached here: nothing was raised
        with pytest.raises(Cancelled, match=signal.Signals(sig).name):
            token.check()
    err = capsys.readouterr().err.splitlines()
    assert err == [f"harness: {signal.Signals(sig).name}: cancelling after the current block "
                   "(signal again to abort)"]


@pytest.mark.parametrize(("first", "second"), [(signal.SIGINT, signal.SIGINT), (signal.SIGINT, signal.SIGTERM),
                                               (signal.SIGTERM, signal.SIGINT)])
def test_second_signal_raises_keyboard_interrupt_at_once(first, second):
    with signals_cancel() as token:
        send(first)
        t0 = time.monotonic()
        with pytest.raises(KeyboardInterrupt) as exc:
            os.kill(os.getpid(), second)
            time.sleep(10 * HANDLER_LATENCY_S)
        assert time.monotonic() - t0 < HANDLER_LATENCY_S
        assert not isinstance(exc.value, Cancelled)  # an abort, not a cancellation
        assert token.signum == first


def test_signal_after_a_programmatic_cancel_aborts():
    token = CancelToken()
    token.cancel()
    with pytest.raises(KeyboardInterrupt), signals_cancel(token):
        send(signal.SIGTERM)


def test_previous_handlers_are_restored(known_handlers):
    before = handlers()
    assert before == known_handlers
    with signals_cancel():
        inside = handlers()
        assert all(inside[sig] is not before[sig] for sig in CANCEL_SIGNALS)
        assert inside[signal.SIGINT] is inside[signal.SIGTERM]  # one handler for both
    assert handlers() == before
    with pytest.raises(Cancelled), signals_cancel() as token:  # left by the cancellation itself
        send(signal.SIGTERM)
        token.check()
    assert handlers() == before
    with pytest.raises(KeyboardInterrupt), signals_cancel():  # left by an abort
        send(signal.SIGINT)
        send(signal.SIGINT)
    assert handlers() == before


def test_nested_blocks_share_a_token_and_restore_in_order():
    with signals_cancel() as outer:
        outer_handler = signal.getsignal(signal.SIGINT)
        with signals_cancel(outer) as inner:
            assert inner is outer and signal.getsignal(signal.SIGINT) is not outer_handler
            send(signal.SIGTERM)
        assert signal.getsignal(signal.SIGINT) is outer_handler
        assert outer.signum == signal.SIGTERM
        with pytest.raises(KeyboardInterrupt):  # the outer block sees it as the second signal
            send(signal.SIGINT)


def test_ignored_signals_stay_ignored():
    signal.signal(signal.SIGTERM, signal.SIG_IGN)  # e.g. started under nohup
    with signals_cancel() as token:
        assert signal.getsignal(signal.SIGTERM) == signal.SIG_IGN
        send(signal.SIGTERM)
        assert not token.requested
        send(signal.SIGINT)  # SIGINT was not ignored: handled
        assert token.signum == signal.SIGINT
    assert signal.getsignal(signal.SIGTERM) == signal.SIG_IGN


def test_outside_the_main_thread_nothing_is_installed():
    mine = CancelToken()
    seen = {}

    def worker():
        with signals_cancel(mine) as token:
            seen["token"] = token
            seen["inside"] = handlers()
        seen["after"] = handlers()

    before = handlers()
    t = threading.Thread(target=worker)
    t.start()
    t.join(timeout=10)
    assert seen["token"] is mine
    assert seen["inside"] == seen["after"] == before


def test_cli_main_runs_the_command_with_a_token_and_exits_130_when_cancelled(monkeypatch, capsys):
    got = {}

    def command(args):
        got["cancel"] = args.cancel
        send(signal.SIGTERM)  # like `kill <pid>` during a run
        args.cancel.check()
        raise AssertionError("check() must raise once cancelled")

    monkeypatch.setattr(cli, "cmd_generate_models", command)
    before = handlers()
    assert cli.main(["generate-models", "--check"]) == cli.EXIT_INTERRUPTED
    assert isinstance(got["cancel"], CancelToken) and got["cancel"].signum == signal.SIGTERM
    assert capsys.readouterr().err.splitlines()[-1] == "harness: interrupted"
    assert handlers() == before


# --------------------------------------------------------------------------- the long loops
# (harness.sim imports MuJoCo: imported in the tests, so the tests above run without it)


def idle_controller(plant, n_z: int = 3):
    """u = 0 whatever z (one dummy state): the loop is then the noise-driven truss, no design needed."""
    from harness.sim import closed_loop

    n_u = len(plant.actuator_ids)
    return closed_loop.DiscreteController(a=np.zeros((1, 1)), b=np.zeros((1, n_z)), c=np.zeros((n_u, 1)),
                                          d=np.zeros((n_u, n_z)), dt_s=PERIOD_S, feedback_rows=np.arange(n_z))


def small_noise(plant, seed: int = 5, n_z: int = 3):
    from harness.sim import closed_loop

    n_u = len(plant.actuator_ids)
    return closed_loop.NoiseSource(W=1e-6 * np.eye(n_u), V=1e-6 * np.eye(n_z), dt_s=PERIOD_S,
                                   rng=np.random.default_rng(seed))


@pytest.mark.mujoco
def test_simulate_stops_after_the_block_that_was_cancelled(plant):
    """Cancelled from inside on_block of block 3 (within the burn-in's split: 150 burn-in ticks give blocks of
    100, 50, 100, ...): exactly three whole blocks handed over and reported, then Cancelled."""
    import mujoco

    from harness.sim import closed_loop

    token = CancelToken()
    blocks, reports = [], []

    def on_block(b):
        blocks.append(b)
        if len(blocks) == 3:
            token.cancel(signal.SIGTERM)

    with pytest.raises(Cancelled, match="SIGTERM"):
        closed_loop.simulate(plant, idle_controller(plant), small_noise(plant), n_ticks=1000, burn_in_ticks=150,
                             block_ticks=100, on_block=on_block, progress=lambda done, total: reports.append(done),
                             cancel=token)
    assert [len(b.t_s) for b in blocks] == [100, 50, 100]
    assert [b.burn_in for b in blocks] == [True, True, False]
    assert reports == [100, 150, 250]  # progress reported for every handed-over block
    t = np.concatenate([b.t_s for b in blocks])
    np.testing.assert_allclose(t, np.arange(250) * PERIOD_S, rtol=0, atol=1e-12)  # contiguous, nothing lost
    for b in blocks:  # whole blocks: every field has every tick
        assert {getattr(b, f).shape[0] for f in ("u", "w", "v", "z", "y", "xhat", "q")} == {len(b.t_s)}
    assert mujoco.get_mjcb_passive() is None  # damping callback removed on the way out


@pytest.mark.mujoco
def test_simulate_completes_when_cancelled_during_its_last_block(plant):
    """A request during the last block: the run is complete, so it returns (the caller checks next)."""
    from harness.sim import closed_loop

    token = CancelToken()
    blocks = []

    def on_block(b):
        blocks.append(b)
        if len(blocks) == 3:
            token.cancel()

    assert closed_loop.simulate(plant, idle_controller(plant), small_noise(plant), n_ticks=300, block_ticks=100,
                                on_block=on_block, cancel=token) == 300
    assert len(blocks) == 3 and token.requested


@pytest.mark.mujoco
def test_simulate_with_a_cancelled_token_simulates_nothing(plant):
    from harness.sim import closed_loop

    token = CancelToken()
    token.cancel()
    blocks = []
    with pytest.raises(Cancelled):
        closed_loop.simulate(plant, idle_controller(plant), small_noise(plant), n_ticks=1000,
                             on_block=blocks.append, cancel=token)
    assert blocks == []


@pytest.mark.mujoco
def test_simulate_linear_checks_the_token():
    from harness.sim import closed_loop
    from oracles import simulate_linear

    ctrl = closed_loop.DiscreteController(a=np.zeros((1, 1)), b=np.zeros((1, 1)), c=np.zeros((1, 1)),
                                          d=np.zeros((1, 1)), dt_s=PERIOD_S, feedback_rows=np.array([0]))
    noise = closed_loop.NoiseSource(W=np.eye(1), V=np.eye(1), dt_s=PERIOD_S, rng=np.random.default_rng(0))
    token = CancelToken()
    args = (0.5 * np.eye(1), np.eye(1), np.eye(1), ctrl, noise)
    assert simulate_linear(*args, n_ticks=250, cancel=token)["y"].shape == (250, 1)
    token.cancel()
    with pytest.raises(Cancelled):
        simulate_linear(*args, n_ticks=250, cancel=token)


@pytest.mark.mujoco
def test_simulate_impulses_with_a_cancelled_token_raises_before_finishing(plant):
    from harness.sim import impulse

    token = CancelToken()
    token.cancel()
    messages = []
    t0 = time.monotonic()
    with pytest.raises(Cancelled):
        impulse.simulate_impulses(plant, sample_rate_hz=1000.0, duration_s=30.0, progress=messages.append,
                                  cancel=token)
    assert messages == [] and time.monotonic() - t0 < 1.0  # not one chunk simulated (the record takes ~20 s)


@pytest.mark.mujoco
def test_simulate_impulses_stops_between_chunks(plant):
    from harness.sim import impulse

    token = CancelToken()
    done = []

    def progress(samples_done):
        done.append(samples_done)
        token.cancel()  # after the first chunk

    with pytest.raises(Cancelled):
        impulse.simulate_impulses(plant, sample_rate_hz=1000.0, duration_s=0.2, threads=3, chunk_samples=50,
                                  progress=progress, cancel=token)
    assert done == [3 * 50]  # samples read, summed over the 3 inputs


@pytest.mark.mujoco
def test_real_sigterm_stops_simulate_impulses_within_one_check_interval(plant):
    """SIGTERM from a timer thread 0.3 s into a 30 s (~20 s wall) impulse test: Cancelled within one
    rollout call (one CANCEL_CHECK_SAMPLES chunk per thread at ~0.3-0.5 ms per sample; taken as 0.75 ms for
    a loaded machine; bound 4x that plus the handler latency)."""
    from harness.sim import impulse

    timer = threading.Timer(0.3, os.kill, args=(os.getpid(), signal.SIGTERM))
    with signals_cancel() as token:
        t0 = time.monotonic()
        timer.start()
        try:
            with pytest.raises(Cancelled, match="SIGTERM"):
                impulse.simulate_impulses(plant, sample_rate_hz=1000.0, duration_s=30.0, cancel=token)
        finally:
            timer.cancel()
        elapsed = time.monotonic() - t0
    per_check_s = impulse.CANCEL_CHECK_SAMPLES * 0.75e-3
    assert 0.3 <= elapsed < 0.3 + 4 * per_check_s + HANDLER_LATENCY_S


def test_immediate_block_raises_at_the_signal():
    """Inside ``immediate()`` (atomic writes only: figures) the first signal raises at once, not at a check."""
    with signals_cancel() as token:
        t0 = time.monotonic()
        with pytest.raises(Cancelled):
            with token.immediate():
                os.kill(os.getpid(), signal.SIGTERM)
                while time.monotonic() - t0 < 5.0:  # a long step with no check() in it
                    pass
        assert time.monotonic() - t0 < 1.0
        assert token.requested and not token.in_immediate
