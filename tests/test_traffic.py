"""Traffic as traffic: signal plans, permitted left turns, queues that clear, no gridlock, the HCM
figures, and one world reused across many layouts."""

from __future__ import annotations

import numpy as np
import pytest

from envs import World, WorldConfig
from envs.config import LayoutConfig, TrafficConfig
from envs.layout import LEFT, STRAIGHT, sample_layout
from envs.signals import PED_DONT_WALK, PED_FLASHING, PED_WALK, VEH_GREEN, VEH_RED, VEH_YELLOW, SignalPlan
from envs.traffic import level_of_service, measure_traffic, traffic_report

QUIET = {"warmup_s": 0.0, "vehicle_demand_vphpl": 0.0, "pedestrian_rate_per_arm": 0.0}


# ---------------------------------------------------------------------------------------------
# signal plans
def _states(plan: SignalPlan, dt: float = 0.25):
    ts = np.arange(0.0, plan.cycle_s, dt)
    return ts, np.array([plan.state(t)[0] for t in ts]), np.array([plan.state(t)[1] for t in ts])


def test_four_arm_default_is_two_phase_with_opposite_arms_together():
    cfg = LayoutConfig()
    assert cfg.signal_plan_resolved == "two_phase"
    assert cfg.phase_groups == ((0, 2), (1, 3))
    _, veh, ped = _states(SignalPlan(cfg, 16.0, offset_s=0.0))
    go = (veh == VEH_GREEN) | (veh == VEH_YELLOW)
    # opposite arms move together, adjacent arms never
    np.testing.assert_array_equal(go[:, 0], go[:, 2])
    np.testing.assert_array_equal(go[:, 1], go[:, 3])
    assert not (go[:, 0] & go[:, 1]).any()
    assert go[:, 0].any() and go[:, 1].any()
    # pedestrians walk only over arms that have red, and only while the parallel traffic moves
    walking = (ped == PED_WALK) | (ped == PED_FLASHING)
    assert not (walking & go).any()
    for a, b in ((0, 1), (1, 0)):
        assert (walking[:, a] & go[:, b]).any()
    assert (ped == PED_DONT_WALK).any()


def test_two_phase_green_holds_the_pedestrian_walk_and_clearance():
    cfg = LayoutConfig(green_s=5.0, ped_walk_s=7.0, ped_clearance_speed_mps=1.0)
    plan = SignalPlan(cfg, 16.0)
    ts, veh, ped = _states(plan, 0.05)
    green0 = ts[veh[:, 0] == VEH_GREEN]
    assert green0.max() - green0.min() == pytest.approx(7.0 + 16.0, abs=0.1)  # lengthened to walk + clearance
    # the walk and the clearance over arm 1 both end before arm 0's yellow
    flash1 = ts[(ped[:, 1] == PED_FLASHING) & (veh[:, 0] != VEH_RED)]
    assert len(flash1) and (veh[np.searchsorted(ts, flash1), 0] == VEH_GREEN).all()


def test_split_plan_and_t_junction_and_y_junction():
    split = LayoutConfig(signal_plan="split")
    assert split.phase_groups == ((0,), (1,), (2,), (3,))
    _, veh, ped = _states(SignalPlan(split, 16.0))
    go = (veh == VEH_GREEN) | (veh == VEH_YELLOW)
    assert go.sum(1).max() == 1  # one arm at a time
    walking = ped == PED_WALK
    assert walking.all(1).any() and not (walking.any(1) & go.any(1)).any()  # an exclusive pedestrian phase
    tee = LayoutConfig(num_arms=3)  # arms at 0, 90, 180: the through road pairs, the stem runs alone
    assert tee.phase_groups == ((0, 2), (1,))
    wye = LayoutConfig(num_arms=3, arm_angles_deg=(0.0, 120.0, 240.0))
    assert wye.signal_plan_resolved == "split" and wye.phase_groups == ((0,), (1,), (2,))
    with pytest.raises(ValueError, match="signal_plan"):
        LayoutConfig(num_arms=3, arm_angles_deg=(0.0, 120.0, 240.0), signal_plan="two_phase")
    with pytest.raises(ValueError, match="signal_plan"):
        LayoutConfig(signal_plan="protected")
    with pytest.raises(ValueError, match="signal_plan"):
        LayoutConfig(signalized=False, signal_plan="split")


# ---------------------------------------------------------------------------------------------
# permitted left turns and the queue head
def _route(world: World, arm: int, turn: int) -> int:
    L = world.layout
    return int(np.flatnonzero((L.route_entry_arm == arm) & (L.route_turn == turn))[0])


def _green_world(arm: int) -> World:
    w = World(WorldConfig(traffic=QUIET), seed=0)
    # pin the plan at the start of the green of ``arm``'s phase
    plan = w.signals
    g = next(i for i, v in enumerate(plan._veh) if v[arm] == VEH_GREEN)
    plan.offset_s = plan.starts[g] - w.time + 0.01
    return w


def test_permitted_left_turn_yields_to_oncoming_traffic_then_goes():
    w = _green_world(0)
    L = w.layout
    left = _route(w, 0, LEFT)
    oncoming = _route(w, 2, STRAIGHT)
    i = w.spawn_vehicle(left, s=float(L.route_s_stop[left]) - 3.0, speed=0.0)
    j = w.spawn_vehicle(oncoming, s=float(L.route_s_stop[oncoming]) - 15.0, speed=10.0)  # ~3 s off
    assert w._conf_vv[i, j]
    entered = {}
    zone_i = w._zin_vv[j, i]  # where the left turn reaches the oncoming route
    for _ in range(200):
        w.step()
        for k, name in ((i, "left"), (j, "oncoming")):
            if w.active[k] and name not in entered and w.s[k] + 0.5 * w.length[k] > (
                    zone_i if k == i else w._zin_vv[i, j]):
                entered[name] = w.time
    assert "left" in entered and "oncoming" in entered
    assert entered["oncoming"] < entered["left"]  # the left turn waited for it
    assert w.contacts == []


def test_left_turn_goes_at_once_without_oncoming_traffic():
    w = _green_world(0)
    L = w.layout
    left = _route(w, 0, LEFT)
    i = w.spawn_vehicle(left, s=float(L.route_s_stop[left]) - 3.0, speed=0.0)
    w.step(30)
    assert w.committed[i] and w.s[i] > L.route_s_stop[left]


def test_only_the_head_of_a_queue_takes_the_junction():
    """A vehicle queued behind one still waiting at the line must not take the junction: it would
    hold its conflict zones while unable to move (two such on crossing routes froze the world)."""
    w = _green_world(0)
    L = w.layout
    r = _route(w, 0, STRAIGHT)
    stop = float(L.route_s_stop[r])
    head = w.spawn_vehicle(r, s=stop - 2.75, speed=0.0, external=True)  # waits at its line
    second = w.spawn_vehicle(r, s=stop - 25.0, speed=6.0)
    assert head >= 0 and second >= 0
    closest = np.inf
    for _ in range(150):
        w.command(head, 0.0, 0.0)
        w.step()
        assert not w.committed[second]
        closest = min(closest, w._v_stopline[second] - (w.s[second] + 0.5 * w.length[second]))
    assert closest < 8.0  # it stood where it would have taken the junction without the rule
    assert w._lead[second] == head


# ---------------------------------------------------------------------------------------------
# no gridlock, over many worlds
GRID_SEEDS = [(False, s) for s in (1, 4, 14, 22)] + [(True, s) for s in (0, 1, 2, 3, 5, 7, 9, 13)]


@pytest.mark.parametrize(("random_layout", "seed"), GRID_SEEDS)
def test_traffic_never_stands_still_longer_than_a_red(random_layout, seed):
    """Worlds that froze for good before the queue-head rule (fixed seeds 1, 4, 14; random 1)
    among others: no stretch with every vehicle still outlasts the longest red (signals) or a
    few seconds (priority rules: someone always has the right of way)."""
    w = World(WorldConfig(random_layout=random_layout), seed=seed)
    V = w.V
    bound = (w.signals.longest_red_s + 5.0) if w.layout.config.signalized else 15.0
    still = longest = 0.0
    for _ in range(600):  # 300 s
        w.step(5)
        act = w.active[:V]
        if act.any() and (w.speed[:V][act] < 0.1).all():
            still += 0.5
        else:
            still = 0.0
        longest = max(longest, still)
    r = traffic_report(w)
    assert longest <= bound, f"every vehicle stood still for {longest} s (bound {bound:.1f} s)"
    assert r.vehicles > 20  # and traffic went through
    assert r.turned_away == 0


# ---------------------------------------------------------------------------------------------
# the HCM figures
def test_level_of_service_thresholds():
    assert [level_of_service(d, True) for d in (5, 10, 15, 30, 50, 70, 100)] == list("AABCDEF")
    assert [level_of_service(d, False) for d in (5, 12, 20, 30, 40, 60)] == list("ABCDEF")
    assert level_of_service(float("nan"), True) == "-"


def test_default_traffic_is_busy_but_unsaturated_and_peak_saturates():
    default = measure_traffic(WorldConfig(), seed=0, duration_s=600)
    assert default.los in ("C", "D"), default.summary()
    assert 0.9 < default.throughput_vph / default.demand_vph < 1.1  # what arrives gets through
    peak = measure_traffic(WorldConfig(traffic=TrafficConfig.preset("peak")), seed=0, duration_s=600)
    assert peak.los == "F", peak.summary()
    assert peak.waiting_to_enter > 20 and peak.mean_delay_s > 2 * default.mean_delay_s
    assert peak.throughput_vph < 0.8 * peak.demand_vph


def test_demand_is_per_lane_and_arrivals_that_find_no_room_wait():
    cfg = WorldConfig(layout=LayoutConfig(lanes_per_direction=(1, 2, 1, 3)),
                      traffic={"warmup_s": 0.0, "vehicle_demand_vphpl": 360.0, "pedestrian_rate_per_arm": 0.0,
                               "max_vehicles": 4})
    w = World(cfg, seed=3)
    np.testing.assert_allclose(w._arrival_p[:4], 1 - np.exp(-np.array([1, 2, 1, 3]) * 0.1 * 0.5))
    w.step(1200)
    c = w.traffic_counts
    assert w.active[: w.V].sum() == 4  # every slot in use ...
    assert w.waiting_vehicles > 0  # ... so arrivals wait to enter, none lost
    # every arrival entered (an agent id each: no pedestrians here), waits, or was turned away
    assert c["arrivals"] == w._next_id + w.waiting_vehicles + c["turned_away"]
    r = traffic_report(w)
    assert r.mean_delay_s > r.completed_delay_s  # the waiting vehicles' delay counts


def test_free_flowing_vehicle_has_no_control_delay():
    cfg = WorldConfig(layout=LayoutConfig(signalized=False), traffic=QUIET)
    w = World(cfg, seed=0)
    L = w.layout
    r = int(np.flatnonzero(L.route_major & (L.route_turn == STRAIGHT))[0])
    w.spawn_vehicle(r, style=1)
    w.step(400)
    c = w.traffic_counts
    assert c["trips"].sum() == 1
    # the major road's straight movement: free flow but for slowing while it asks for the junction
    assert 0.0 <= c["delay_s"].sum() < 3.0


def test_unknown_traffic_preset_is_an_error():
    with pytest.raises(ValueError, match="unknown traffic preset 'rush'"):
        TrafficConfig.preset("rush")
    with pytest.raises(ValueError, match="vehicle_demand_vphpl"):
        TrafficConfig(vehicle_demand_vphpl=-1.0)


# ---------------------------------------------------------------------------------------------
# one world, many layouts
def test_one_world_reset_onto_many_layouts_matches_fresh_worlds():
    """A world reset onto new layouts keeps nothing sized or indexed for the old one: stepping it
    equals stepping a fresh world built with the same seed (this read past the route tables)."""
    reused = World(WorldConfig(random_layout=True), seed=0)
    for seed in range(1, 25):
        reused.reset(seed=seed)
        reused.step(40)
        if seed % 6 == 0:
            fresh = World(WorldConfig(random_layout=True), seed=seed)
            fresh.step(40)
            a, b = reused.state_arrays(), fresh.state_arrays()
            for k in a:
                np.testing.assert_array_equal(a[k], b[k], err_msg=f"seed {seed}: {k}")
        assert np.isfinite(reused.pos).all() and np.isfinite(reused.speed).all()
    free = ~reused.active[: reused.V]
    assert (reused.path[: reused.V][free] == 0).all()


def test_random_layouts_are_drawn_like_real_roads():
    rng = np.random.default_rng(0)
    for _ in range(200):
        lay = sample_layout(rng)
        if not lay.signalized:
            assert max(lay.lanes) <= 2
            if lay.opposite_pairs:
                major = lay.opposite_pairs[0]
                assert max(lay.lanes) == max(lay.lanes[m] for m in major)


# ---------------------------------------------------------------------------------------------
# learners always find a place
def test_scripted_traffic_leaves_the_reserved_slots_free():
    cfg = WorldConfig(traffic={**TrafficConfig.preset("peak").to_dict(), "max_vehicles": 12})
    w = World(cfg, seed=0, reserved_slots=2)
    for _ in range(40):
        w.step(10)
        assert w.active[: w.V].sum() <= 10
    assert w.waiting_vehicles > 0  # saturated: it would have filled them
    L = w.layout
    r = int(L.routes_by_arm[0][0])
    slots = [w.spawn_vehicle(r, s=8.0 + 12.0 * k, speed=0.0, external=True) for k in range(2)]
    assert min(slots) >= 0
    with pytest.raises(ValueError, match="reserved_slots"):
        World(cfg, seed=0, reserved_slots=13)


@pytest.mark.parametrize("traffic", ["default", "peak"])
def test_every_seed_gives_an_episode(traffic):
    """Seeds 8 and 219 could not reset (every start stayed occupied); one env reused across seeds,
    and a saturated junction, must always place the learner."""
    import gymnasium as gym

    env = gym.make("jam/Intersection-v1", world={"traffic": TrafficConfig.preset(traffic).to_dict()},
                   observe_raster=False)
    seeds = [8, 219, *range(0, 40 if traffic == "default" else 12)]
    for s in seeds:
        obs, info = env.reset(seed=s)
        assert np.isfinite(obs["agents"]).all()
        env.step(env.action_space.sample())
    for _ in range(5):  # plain resets into the running traffic
        env.reset()
    env.close()


def test_a_start_that_cannot_fit_is_an_error_at_construction():
    import gymnasium as gym

    with pytest.raises(ValueError, match="ego_start_distance_m"):
        gym.make("jam/Intersection-v1", ego_start_distance_m=80.0)


def test_the_v0_ids_say_to_use_v1():
    import gymnasium as gym

    with pytest.raises(gym.error.DeprecatedEnv, match="jam/Intersection-v1"):
        gym.make("jam/Intersection-v0")
