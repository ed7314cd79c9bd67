"""Gait clock: foot phases, contact schedule, swing progress and the swing-height references."""

from __future__ import annotations

import math

import pytest
import torch

from semloco.planning import (
    BEHAVIOUR_DIM,
    BEHAVIOUR_FIELDS,
    TROT,
    WALK_DIAGONAL_SEQUENCE,
    WALK_LATERAL_SEQUENCE,
    BehaviourParams,
    advance_phase,
    foot_clocks,
    foot_phases,
    nominal_footholds,
    normalised_foot_phase,
    pack_behaviour,
    split_behaviour,
    swing_height_reference,
    swing_height_reference_strict,
    swing_mask,
    swing_progress,
    time_to_touchdown,
)
from semloco.robot import LEGS

# Phases sampled between the schedule's switching instants (k/4 cycles and k/4 + d).
PHASES = (torch.arange(800, dtype=torch.float64) + 0.5) / 800


def lift_off_order(offsets, duty=0.75):
    """Legs in the order they lift off within one cycle starting at gait phase 0."""
    phases = foot_phases(PHASES, torch.tensor(offsets, dtype=torch.float64))
    swing = swing_mask(phases, duty)
    starts = swing & ~torch.roll(swing, 1, dims=0)           # stance → swing transitions
    first = [int(starts[:, leg].nonzero()[0]) for leg in range(4)]
    return [LEGS[leg] for leg in sorted(range(4), key=first.__getitem__)]


def test_foot_phases_follow_the_offset_formula():
    t = torch.tensor([0.1, 0.9])
    phases = foot_phases(t, torch.tensor(WALK_DIAGONAL_SEQUENCE))
    # FL = t + p + o + b, FR = t + o, RL = t + b, RR = t + p with (p, o, b) = (0.5, 0.75, 0)
    expected = torch.tensor([[0.35, 0.85, 0.1, 0.6], [0.15, 0.65, 0.9, 0.4]])
    torch.testing.assert_close(phases, expected)


def test_four_beat_walks_lift_feet_a_quarter_cycle_apart_in_sequence():
    assert lift_off_order(WALK_DIAGONAL_SEQUENCE) == ["FR", "RR", "FL", "RL"]
    assert lift_off_order(WALK_LATERAL_SEQUENCE) == ["FL", "RR", "FR", "RL"]
    # Lateral sequence: each hind foot is followed by the fore foot of the same side.
    order = lift_off_order(WALK_LATERAL_SEQUENCE)
    for i, leg in enumerate(order):
        if leg[0] == "R":
            assert order[(i + 1) % 4] == "F" + leg[1]


@pytest.mark.parametrize("offsets", [WALK_DIAGONAL_SEQUENCE, WALK_LATERAL_SEQUENCE])
@pytest.mark.parametrize("duty,stance_feet", [(0.75, 3), (0.5, 2), (0.25, 1)])
def test_four_beat_walk_has_the_duty_number_of_feet_down_at_every_phase(offsets, duty, stance_feet):
    phases = foot_phases(PHASES, torch.tensor(offsets, dtype=torch.float64))
    stance = (~swing_mask(phases, duty)).sum(-1)
    assert (stance == stance_feet).all()


def test_trot_moves_diagonal_pairs_together():
    phases = foot_phases(PHASES, torch.tensor(TROT, dtype=torch.float64))
    swing = swing_mask(phases, 0.5)
    assert torch.equal(swing[:, 0], swing[:, 3]) and torch.equal(swing[:, 1], swing[:, 2])
    assert not (swing[:, 0] & swing[:, 1]).any()


def test_any_duty_keeps_the_time_averaged_stance_count_at_four_times_duty():
    for duty in (0.55, 0.6, 0.8):
        phases = foot_phases(PHASES, torch.tensor(WALK_DIAGONAL_SEQUENCE, dtype=torch.float64))
        mean_stance = (~swing_mask(phases, duty)).sum(-1).double().mean()
        assert abs(mean_stance.item() - 4 * duty) < 0.01


def test_each_cycle_starts_with_stance_and_the_clock_sign_is_the_schedule():
    duty = 0.75
    phi = torch.tensor([0.0, 0.3, 0.7499, 0.75, 0.875, 0.9999])
    assert swing_mask(phi, duty).tolist() == [False, False, False, True, True, True]
    psi = normalised_foot_phase(phi, duty)
    torch.testing.assert_close(psi, torch.tensor([0.0, 0.2, 0.49993, 0.5, 0.75, 0.9998]),
                               atol=1e-5, rtol=0)
    clocks = foot_clocks(PHASES.float()[:, None].expand(-1, 4), 0.6)
    swing = swing_mask(PHASES.float()[:, None].expand(-1, 4), 0.6)
    assert (clocks[~swing] > 0).all() and (clocks[swing] < 0).all()


def test_swing_progress_runs_zero_to_one_over_the_swing_and_is_zero_in_stance():
    phi = torch.tensor([0.2, 0.75, 0.8125, 0.875, 0.99])
    torch.testing.assert_close(swing_progress(phi, 0.75), torch.tensor([0.0, 0.0, 0.25, 0.5, 0.96]))
    per_env_duty = torch.tensor([0.5, 0.8])
    phases = torch.tensor([[0.75, 0.75, 0.75, 0.75], [0.9, 0.9, 0.5, 0.5]])
    torch.testing.assert_close(swing_progress(phases, per_env_duty),
                               torch.tensor([[0.5, 0.5, 0.5, 0.5], [0.5, 0.5, 0.0, 0.0]]))


def test_advance_phase_wraps_and_time_to_touchdown_counts_to_the_wrap():
    phase = advance_phase(torch.tensor([0.99, 0.5]), torch.tensor([2.0, 1.0]), 0.02)
    torch.testing.assert_close(phase, torch.tensor([0.03, 0.52]))
    tau = time_to_touchdown(torch.tensor([[0.0, 0.5, 0.75, 0.9]]), torch.tensor([2.0]))
    torch.testing.assert_close(tau, torch.tensor([[0.5, 0.25, 0.125, 0.05]]))


def test_swing_height_references_match_hand_values():
    phi = torch.tensor([0.0, 1 / 6, 0.5, 1.0])
    s = 0.08
    expected = torch.tensor([0.02, 0.08 * math.sqrt(0.5) + 0.02, 0.10, 0.02])
    torch.testing.assert_close(swing_height_reference(phi, s), expected, atol=1e-6, rtol=0)
    torch.testing.assert_close(swing_height_reference(phi, s, delta_z=0.0), expected - 0.02,
                               atol=1e-6, rtol=0)
    torch.testing.assert_close(swing_height_reference_strict(phi, s),
                               torch.tensor([0.0, 0.04, 0.08, 0.0]), atol=1e-6, rtol=0)


def test_sqrt_sine_profile_lies_above_the_strict_one_and_peaks_mid_swing():
    phi = torch.linspace(0, 1, 101)
    relu = swing_height_reference(phi, 0.08, delta_z=0.0)
    strict = swing_height_reference_strict(phi, 0.08)
    assert (relu >= strict - 1e-7).all()
    assert relu.argmax() == 50 and torch.isfinite(relu).all()
    assert relu[10] > 1.75 * strict[10]                    # rapid lift-off: 56 % vs 31 % at φ = 0.1
    assert relu[25] > 0.8 * 0.08                           # and above 80 % of the apex by φ = 0.25


def test_nominal_footholds_follow_leg_order_and_broadcast():
    nominal = nominal_footholds(torch.tensor(0.28), torch.tensor(0.45))
    expected = torch.tensor([[0.225, 0.14], [0.225, -0.14], [-0.225, 0.14], [-0.225, -0.14]])
    torch.testing.assert_close(nominal, expected)
    batched = nominal_footholds(torch.tensor([0.2, 0.3]), torch.tensor([0.4, 0.5]))
    assert batched.shape == (2, 4, 2)
    torch.testing.assert_close(batched[1, 0], torch.tensor([0.25, 0.15]))


def test_behaviour_vector_layout_and_round_trip():
    params = BehaviourParams()
    vector = params.to_vector(gait_phase=0.1)
    assert vector.shape == (BEHAVIOUR_DIM,) == (len(BEHAVIOUR_FIELDS),)
    fields = split_behaviour(vector)
    assert fields.base_height == 0.30 and fields.swing_height == 0.08
    torch.testing.assert_close(fields.phase_offsets, torch.tensor([0.5, 0.75, 0.0]))
    torch.testing.assert_close(fields.foot_clocks,
                               foot_clocks(foot_phases(torch.tensor(0.1), fields.phase_offsets), 0.75))
    scalars = (fields.frequency, fields.duty, fields.stance_width, fields.stance_length)
    torch.testing.assert_close(torch.stack(scalars), torch.tensor([2.0, 0.75, 0.28, 0.45]))
    batch = vector.expand(5, BEHAVIOUR_DIM)
    repacked = pack_behaviour(*split_behaviour(batch))
    assert torch.equal(repacked, batch)


def test_bad_behaviour_values_raise():
    with pytest.raises(ValueError, match="duty"):
        BehaviourParams(duty=1.0)
    with pytest.raises(ValueError, match="frequency"):
        BehaviourParams(frequency=0.0)
    with pytest.raises(ValueError, match="phase_offsets"):
        BehaviourParams(phase_offsets=(0.5, 0.25))
    with pytest.raises(ValueError, match="behaviour"):
        split_behaviour(torch.zeros(3, 12))
    with pytest.raises(ValueError, match="phase_offsets"):
        foot_phases(torch.zeros(2), torch.zeros(2, 4))
