"""The replay's pure core (``ticks.ReplayTicks``), driven with a ``for`` loop: no threads,
sockets or clocks. N frames at R Hz with faults F give exactly these packets, numbers and
counts."""

from __future__ import annotations

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mocapstream.codecs import calc
from mocapstream.framenumbers import FrameNumbers
from mocapstream.replay.faults import FaultConfig
from mocapstream.replay.packets import Packetizer, calc_masks
from mocapstream.replay.ticks import ReplayTicks, replay_ticks
from mocapstream.synth import generate


def _frames_of(ticks) -> list[int]:
    return [int(f) for t in ticks for p in t.packets for f in calc.decode(p)["frame"]]


def test_n_frames_at_r_hz_give_the_codec_bytes_at_i_over_r():
    frames = generate(40, 240.0, seed=1)
    core = replay_ticks(frames, rate_hz=200.0, speed=2.0)
    ticks = list(core)
    assert [t.index for t in ticks] == list(range(40))
    assert [t.offset_ns for t in ticks] == [round(i * 1e9 / 400) for i in range(40)]
    assert ticks[3].offset_s == pytest.approx(3 / 400)
    masks = calc_masks(frames)
    assert [t.packets for t in ticks] == [[calc.encode(frames[i], field_mask=int(masks[i]))]
                                          for i in range(40)]
    assert [t.played for t in ticks] == [[(0, i)] for i in range(40)]
    assert core.ended == "end of capture" and core.flush() == []
    assert core.ticks == core.frames_played == core.frames_intact() == 40
    assert core.fault_counts() == dict.fromkeys(core.fault_counts(), 0)
    assert core.expected() == {"gaps": 0, "duplicates": 0, "reordered": 0, "restarts": 0}


def test_performers_share_ticks_and_a_longer_capture_goes_on_alone():
    a, b = generate(5, 60.0, seed=1), generate(3, 60.0, seed=2)
    ticks = list(replay_ticks([a, b], rate_hz=60.0))
    assert [t.played for t in ticks] == [[(0, 0), (1, 0)], [(0, 1), (1, 1)],
                                         [(0, 2), (1, 2)], [(0, 3)], [(0, 4)]]
    avatars = [int(calc.decode(p)["avatar"][0]) for t in ticks for p in t.packets]
    assert avatars == [0, 1, 0, 1, 0, 1, 0, 0]


def test_duration_plans_only_the_ticks_due_before_it():
    core = replay_ticks(generate(100, 60.0), rate_hz=200.0, duration=0.1)
    assert len(list(core)) == 20 and core.ended == "duration"


def test_loop_continue_numbers_keep_increasing_and_restart_sends_them_again():
    frames = generate(4, 60.0)
    core = replay_ticks(frames, rate_hz=60.0, loop=True, frames=10, start=1)
    ticks = list(core)
    assert _frames_of(ticks) == list(range(1, 11))
    assert core.loops == 3  # passes 1-3, 4-6, 7-9, 10: three times back to the start
    core = replay_ticks(frames, rate_hz=60.0, loop=True, loop_frames="restart", frames=10)
    ticks = list(core)
    assert _frames_of(ticks) == [0, 1, 2, 3, 0, 1, 2, 3, 0, 1]
    assert core.loops == 2 and core.expected()["restarts"] == 2


def test_planning_counts_nothing_until_a_tick_is_applied():
    core = replay_ticks(generate(30, 60.0), rate_hz=60.0,
                        faults=FaultConfig(drop=0.5, restart_every=5, seed=1))
    plan = core.plan()
    planned = [next(plan) for _ in range(20)]
    assert core.ticks == core.frames_played == core.restarts == 0
    assert sum(core.fault_counts().values()) == 0
    tick = core.apply(planned[0])
    assert tick.index == 0 and core.ticks == 1 and core.frames_played == 1
    plan.close()


def test_faults_give_exactly_the_counts_a_receiver_sees():
    frames = generate(600, 60.0)
    cfg = FaultConfig(drop=0.05, duplicate=0.05, reorder=0.05, truncate=0.05, corrupt=0.05,
                      restart_every=150, seed=11)
    core = replay_ticks(frames, rate_hz=60.0, faults=cfg)
    wire = [p for t in core for p in t.packets] + core.flush()
    f = core.fault_counts()
    assert min(f.values()) > 0 and f["restarts"] == 3
    assert len(wire) == 600 - f["dropped"] + f["duplicated"]
    fn = FrameNumbers()
    bad = 0
    for p in wire:
        try:
            fn.note(int(calc.decode(p)["frame"][0]))
        except Exception:
            bad += 1
    assert bad == f["truncated"] + f["corrupted"]
    seen = {k: getattr(fn, k) for k in ("gaps", "duplicates", "reordered", "restarts")}
    assert seen == core.expected() == {
        "gaps": f["dropped"] + f["truncated"] + f["corrupted"],
        "duplicates": f["duplicated"], "reordered": f["reordered"], "restarts": 3}
    assert core.frames_intact() == 600 - bad - f["dropped"]


def test_a_packetizer_for_all_and_sources_as_arrays():
    frames = generate(3, 60.0)
    core = ReplayTicks([frames], Packetizer("calc-legacy"), rate_hz=60.0)
    assert [len(t.packets) for t in core] == [1, 1, 1]
    with pytest.raises(ValueError, match="loop_frames"):
        ReplayTicks([frames], Packetizer(), rate_hz=60.0, loop_frames="again")


_probability = st.floats(0.0, 0.15)


@settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(n=st.integers(1, 40), performers=st.integers(1, 3), loop_to=st.integers(0, 100),
       drop=_probability, duplicate=_probability, reorder=_probability,
       truncate=_probability, corrupt=_probability,
       restart_every=st.one_of(st.none(), st.integers(2, 40)), seed=st.integers(0, 2**32 - 1))
def test_every_frame_is_accounted_for_and_a_seed_is_reproducible(
        n, performers, loop_to, drop, duplicate, reorder, truncate, corrupt, restart_every,
        seed):
    captures = [generate(n + k, 60.0, seed=k) for k in range(performers)]
    cfg = FaultConfig(drop=drop, duplicate=duplicate, reorder=reorder, truncate=truncate,
                      corrupt=corrupt, restart_every=restart_every, seed=seed)
    options = {"rate_hz": 60.0, "faults": cfg}
    if loop_to:
        options.update(loop=True, frames=loop_to)

    def run() -> tuple:
        core = replay_ticks(captures, **options)
        ticks = list(core)
        return core, ticks, [p for t in ticks for p in t.packets] + core.flush()

    core, ticks, wire = run()
    per = [loop_to if loop_to else n + k for k in range(performers)]
    played = [a for t in ticks for a, _ in t.played]
    assert [played.count(k) for k in range(performers)] == per  # every frame played once
    assert core.frames_played == sum(per) and core.ticks == len(ticks) == max(per)
    f = core.fault_counts()
    assert len(wire) == sum(per) - f["dropped"] + f["duplicated"]
    assert core.frames_intact() == sum(per) - f["dropped"] - f["truncated"] - f["corrupted"]
    # what a receiver counts over the packets that went out is what the core expects
    fns = [FrameNumbers() for _ in range(performers)]
    for p in wire:
        try:
            got = calc.decode(p)
        except Exception:
            continue
        fns[int(got["avatar"][0])].note(int(got["frame"][0]))
    e = core.expected()
    assert e == {k: sum(getattr(fn, k) for fn in fns) for k in e}
    if restart_every is None and n >= 2:  # and the injected faults, outside the documented
        # edges (a one-frame loop pass, a run cut short right after a restart)
        assert e["duplicates"] == f["duplicated"] and e["reordered"] == f["reordered"]
        assert e["gaps"] == f["dropped"] + f["truncated"] + f["corrupted"]
    if restart_every is None:  # numbers are monotone across loops ("continue")
        for k in range(performers):
            nums = [num for t in ticks for a, num in t.played if a == k]
            assert nums == list(range(per[k]))
    assert run()[2] == wire  # the same seed: the same bytes


def test_the_readme_example_prints_what_it_says():
    from mocapstream.replay import FaultConfig as Config
    from mocapstream.replay import replay_ticks as from_package

    core = from_package(generate(600, 60.0), rate_hz=60.0, faults=Config(drop=0.05, seed=1))
    wire = [packet for tick in core for packet in tick.packets] + core.flush()
    assert (len(wire), core.fault_counts()["dropped"], core.expected()["gaps"]) == (574, 26, 26)
