"""The composable robosuite family (reach-*, avoid-obstacle, push-*, explore) and rs/<Env>.

One scene is built per module and shared by the bare family envs (suite.make costs ~1-2 s).
"""

import warnings

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from composable_sql.errors import CsqlError
from composable_sql.tasks import get_task, make_env
from composable_sql.tasks.robosuite import arm_family as rt
from tests.helpers import UNBOUNDED_WARNING

FAMILY = list(rt.FAMILY)
ACTIONS = np.random.default_rng(0).uniform(-1, 1, (30, 3)).astype(np.float32)
LEFT, FORWARD, UP = np.array([0, 1, 0], np.float32), np.array([1, 0, 0], np.float32), np.array([0, 0, 1], np.float32)


@pytest.fixture(scope="module")
def envs():
    first = rt.ManipulationEnv("reach-left")
    out = {"reach-left": first}
    out.update({name: rt.ManipulationEnv(name, scene=first.scene) for name in FAMILY if name != "reach-left"})
    yield out
    first.close()


def run(env, seed, actions):
    obs, _ = env.reset(seed=seed)
    rows = [env.step(a) for a in actions]
    return np.array([obs] + [r[0] for r in rows]), np.array([r[1] for r in rows]), [r[4] for r in rows]


# -- plain math -------------------------------------------------------------------------------
def test_segment_and_box_distances():
    a, b = np.zeros(3), np.array([0.0, 0.0, 1.0])
    assert rt.segment_distance([0.3, 0.4, 0.5], a, b) == pytest.approx(0.5)  # beside the axis
    assert rt.segment_distance([0.0, 0.0, 1.5], a, b) == pytest.approx(0.5)  # beyond the top end
    assert rt.segment_distance([0.0, 0.3, -0.4], a, b) == pytest.approx(0.5)  # below the bottom end
    low, high = np.zeros(3), np.ones(3)
    assert rt.box_distance([0.5, 0.5, 0.5], low, high) == 0.0
    assert rt.box_distance([1.3, -0.4, 0.5], low, high) == pytest.approx(0.5)


def test_avoid_reach_and_explore_terms():
    x, y = rt.COLUMN_XY
    touching = rt.column_clearance(np.array([x + 0.01, y, rt.TABLE_TOP[2] + 0.2]))
    assert touching == pytest.approx(0.01 - rt.COLUMN_RADIUS - rt.EEF_RADIUS)
    t = rt.avoid_terms(touching)
    assert t["contact"] == -rt.CONTACT_PENALTY and t["proximity"] == pytest.approx(
        -rt.PROXIMITY_SCALE * (rt.AVOID_MARGIN - touching))
    assert rt.avoid_terms(rt.AVOID_MARGIN + 0.01) == {"proximity": 0.0, "contact": 0.0}
    assert rt.reach_terms(np.array([0.0, 0.1, 1.0]), 1, 0.4)["distance"] == pytest.approx(-rt.REACH_SCALE * 0.3)
    inside = rt.explore_terms(np.array([0.0, 0.0, 1.0]), np.array([0.3, 0.4, 0.0]))
    assert inside == {"speed": pytest.approx(rt.SPEED_SCALE * 0.5), "outside": 0.0}
    assert rt.explore_terms(np.array([0.0, 0.0, 1.5]), np.zeros(3))["outside"] == pytest.approx(
        -rt.OUTSIDE_SCALE * (1.5 - rt.WORKSPACE[1][2]))


# -- the envs -------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", FAMILY)
def test_family_task_passes_check_env(envs, name):
    check_env(envs[name], skip_render_check=True)


def test_rs_task_passes_check_env_and_truncates():
    env = make_env("rs/Lift")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # any other check_env warning fails the test
        # unbounded Box: robosuite's proprio state has no bounds
        warnings.filterwarnings("ignore", message=UNBOUNDED_WARNING)
        check_env(env.unwrapped, skip_render_check=True)
    obs, _ = env.reset(seed=0)
    assert obs.dtype == np.float32 and env.action_space.shape == (4,)  # OSC_POSITION + gripper
    _, _, term, trunc, info = env.step(env.action_space.sample())
    assert not term and not trunc and isinstance(info["success"], bool) and set(info["reward_terms"]) == {"reward"}
    assert get_task("rs/Lift").horizon == 500 and get_task("rs/Door").reward_terms == ("reward",)
    acts = np.random.default_rng(1).uniform(-1, 1, (5, 4)).astype(np.float32)
    a, b, c = run(env, 7, acts)[0], run(env, 7, acts)[0], run(env, 8, acts)[0]
    np.testing.assert_array_equal(a, b)  # robosuite's own rng is reseeded from reset(seed=)
    assert not np.allclose(a[0], c[0])  # the cube placement differs
    env.close()


def test_unknown_rs_env_lists_the_known_ones():
    with pytest.raises(CsqlError, match=r"unknown robosuite env 'Foo'; known: .*Door, Lift, .*Stack"):
        get_task("rs/Foo")
    with pytest.raises(CsqlError, match="unknown manipulation task 'reach-up'"):
        rt.ManipulationEnv("reach-up")


def test_reset_seed_reproduces_the_episode(envs):
    env = envs["reach-left"]
    obs_a, rew_a, _ = run(env, 3, ACTIONS)
    obs_c, _, _ = run(env, 4, ACTIONS)  # in between: another seed, so a stale state would show
    obs_b, rew_b, _ = run(env, 3, ACTIONS)
    np.testing.assert_array_equal(obs_a, obs_b)
    np.testing.assert_array_equal(rew_a, rew_b)
    assert not np.allclose(obs_a[0], obs_c[0])  # start pose and cube differ with the seed


def test_observations_are_float32_inside_the_space_and_share_one_layout(envs):
    obs, _, infos = run(envs["explore"], 0, ACTIONS)
    space = envs["explore"].observation_space
    assert obs.dtype == np.float32 and obs.shape == (31, 12)
    assert all(space.contains(o) for o in obs)
    np.testing.assert_allclose(obs[1:, 0:3], [i["eef_pos"] for i in infos], atol=1e-6)
    np.testing.assert_allclose(obs[1:, 9:12], obs[1:, 6:9] - obs[1:, 0:3], atol=1e-5)
    for name in FAMILY:  # every task: the same spaces, the same observations for the same seed and actions
        assert envs[name].observation_space == space and envs[name].action_space == envs["explore"].action_space
    own = rt.ManipulationEnv("push-left")  # a scene of its own: the same observations from another simulation
    try:
        np.testing.assert_array_equal(run(own, 0, ACTIONS)[0], obs)
    finally:
        own.close()


def terms_from_state(name: str, o: np.ndarray) -> dict[str, float]:
    """The task's reward terms recomputed from the observation after the step (eef, eef velocity, cube)."""
    kind, axis, target = rt.FAMILY[name]
    eef, vel, cube = (np.asarray(o[i:i + 3], np.float64) for i in (0, 3, 6))
    if kind == "reach":
        return {"distance": -rt.REACH_SCALE * abs(eef[axis] - target)}
    if kind == "push":
        return {"eef_to_cube": -rt.PUSH_EEF_SCALE * np.linalg.norm(eef - cube),
                "cube_to_region": -rt.PUSH_CUBE_SCALE * abs(cube[axis] - target)}
    if kind == "avoid":
        clearance = rt.column_clearance(eef)
        return {"proximity": -rt.PROXIMITY_SCALE * max(0.0, rt.AVOID_MARGIN - clearance),
                "contact": -rt.CONTACT_PENALTY * float(clearance < 0)}
    low, high = rt.WORKSPACE
    return {"speed": rt.SPEED_SCALE * np.linalg.norm(vel),
            "outside": -rt.OUTSIDE_SCALE * np.linalg.norm(np.maximum(np.maximum(low - eef, 0), eef - high))}


@pytest.mark.parametrize("name", FAMILY)
def test_reward_terms_sum_to_the_reward_and_info_is_complete(envs, name):
    obs, rewards, infos = run(envs[name], 1, ACTIONS[:10])
    spec = get_task(name)
    for o, r, info in zip(obs[1:], rewards, infos, strict=True):
        assert tuple(info["reward_terms"]) == spec.reward_terms
        want = terms_from_state(name, o)  # independent of the env's own term functions (float32 state)
        assert info["reward_terms"] == pytest.approx(want, rel=1e-5, abs=1e-4)
        assert sum(want.values()) == pytest.approx(r, rel=1e-5, abs=1e-4)
        assert isinstance(info["collision"], bool) and isinstance(info["success"], bool)
        assert info["eef_pos"].shape == (3,)
        assert ("target" in info) == name.startswith(("reach", "push"))


def test_driving_into_the_column_collides_and_going_around_reaches_left(envs):
    env = envs["reach-left"]
    _, _, infos = run(env, 0, [LEFT] * 30)
    first = next(i for i, info in enumerate(infos) if info["collision"])
    assert not infos[0]["collision"] and infos[first]["clearance"] < 0  # straight left runs into the column
    infos = drive_until_success(env, [FORWARD] * 12)  # in front of the column, then left
    assert not any(i["collision"] for i in infos)
    assert infos[-1]["success"] and abs(infos[-1]["eef_pos"][1] - 0.40) < rt.REGION_HALF_WIDTH
    assert infos[-1]["reward_terms"]["distance"] > infos[0]["reward_terms"]["distance"]
    infos = drive_until_success(env, [UP] * 20)  # over the column
    assert not any(i["collision"] for i in infos) and infos[-1]["success"]
    assert len(infos) < rt.HORIZON  # both detours fit in an episode


def drive_until_success(env, prefix, seed=0):
    """The prefix actions, then full left until reach-left reports success (at most a horizon)."""
    env.reset(seed=seed)
    infos = [env.step(a)[4] for a in prefix]
    while not infos[-1]["success"] and len(infos) < rt.HORIZON:
        infos.append(env.step(LEFT)[4])
    return infos


def test_avoid_obstacle_success_is_decided_at_the_horizon():
    env = make_env("avoid-obstacle")
    env.reset(seed=0)
    flags = [env.step(np.zeros(3, np.float32))[2:5] for _ in range(rt.HORIZON)]
    assert [term for term, _, _ in flags] == [False] * rt.HORIZON  # never terminated
    assert [trunc for _, trunc, _ in flags] == [False] * (rt.HORIZON - 1) + [True]  # truncated at the horizon
    assert [info["success"] for *_, info in flags] == [False] * (rt.HORIZON - 1) + [True]
    env.reset(seed=0)
    infos = [env.step(LEFT)[4] for _ in range(rt.HORIZON)]
    assert infos[-1]["collided"] and not infos[-1]["success"] and min(i["reward_terms"]["contact"] for i in infos) < 0
    env.close()


def test_combined_reach_left_and_avoid_steps_with_the_mean_reward():
    spec = get_task("reach-left+avoid-obstacle")
    assert spec.reward_terms == ("reach-left/distance", "avoid-obstacle/proximity", "avoid-obstacle/contact")
    env = make_env("reach-left+avoid-obstacle")
    env.reset(seed=2)
    for _ in range(40):  # straight left, until the column is hit
        _, reward, _, _, info = env.step(LEFT)
        parts = info["parts"]
        r_reach = sum(parts["reach-left"]["reward_terms"].values())
        r_avoid = sum(parts["avoid-obstacle"]["reward_terms"].values())
        assert reward == pytest.approx(0.5 * (r_reach + r_avoid), abs=1e-9)
        assert sum(info["reward_terms"].values()) == pytest.approx(reward, abs=1e-9)
        assert r_reach == pytest.approx(sum(rt.reach_terms(info["eef_pos"], 1, 0.40).values()))
        if info["collision"]:
            break
    assert info["collision"] and r_avoid < 0  # straight left: the avoid part pays
    env.close()


def test_a_combined_arm_task_steps_one_scene_and_matches_separate_envs():
    """The combined arm env steps one simulator (its constituents are views of one scene) and reports exactly what
    two separate scenes, reset with the same seed and given the same actions, report."""
    from composable_sql.tasks.combined import CombinedEnv

    names = ("reach-left", "avoid-obstacle")
    shared = CombinedEnv([get_task(n) for n in names])
    assert shared.shared and shared.envs[1].scene is shared.envs[0].scene
    separate = CombinedEnv([get_task(n) for n in names])
    separate.envs[1] = rt.ManipulationEnv(names[1])  # its own scene: the lockstep of two simulators
    separate.shared = False
    rng = np.random.default_rng(0)
    for seed in (3, 4):
        (o1, i1), (o2, i2) = shared.reset(seed=seed), separate.reset(seed=seed)
        assert np.array_equal(o1, o2) and i1["parts"]["avoid-obstacle"]["clearance"] == i2["parts"][
            "avoid-obstacle"]["clearance"]
        for _ in range(60):
            a = rng.uniform(-1, 1, 3).astype(np.float32)
            a1, a2 = shared.step(a), separate.step(a)
            assert np.array_equal(a1[0], a2[0]) and a1[1] == a2[1] and a1[2:4] == a2[2:4]
            assert a1[4]["reward_terms"] == a2[4]["reward_terms"] and a1[4]["success"] == a2[4]["success"]
            for n in names:
                p1, p2 = a1[4]["parts"][n], a2[4]["parts"][n]
                assert p1.keys() == p2.keys()
                assert all(np.array_equal(p1[k], p2[k]) if isinstance(p1[k], np.ndarray) else p1[k] == p2[k]
                           for k in p1)
    shared.close()
    separate.close()


def test_recorder_hooks(envs):
    import mujoco

    env = envs["reach-forward"]
    env.reset(seed=0)
    model, data = env.mujoco_model_data()
    assert isinstance(model, mujoco.MjModel) and isinstance(data, mujoco.MjData)
    site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, env.scene.eef_site_name)
    np.testing.assert_allclose(data.site_xpos[site], env.scene.eef_pos())
    marks = env.markers()
    assert marks["obstacle"]["kind"] == "capsule" and marks["obstacle"]["radius"] == rt.COLUMN_RADIUS
    assert marks["target"]["pos"][0] == pytest.approx(0.15) and marks["target"]["half_sizes"][0] == 0.05
    assert "target" not in envs["avoid-obstacle"].markers()


def test_task_specs_declare_defaults_and_metrics():
    for name in FAMILY:
        spec = get_task(name)
        assert spec.horizon == rt.HORIZON and spec.default_steps <= 16_000 and spec.metrics is not None
    m = rt.manipulation_metrics([{"collided": True, "clearance": -0.01, "distance_to_target": 0.1},
                                 {"collided": False, "clearance": 0.05, "distance_to_target": 0.3}])
    assert m == {"collision_rate": 0.5, "final_clearance": pytest.approx(0.02),
                 "final_distance_to_target": pytest.approx(0.2)}
    # reached (some step in the region) and reached while never colliding; a combined task's parts count too
    reach = [{"collided": c, "clearance": 0.1, "reached": r} for c, r in ((True, True), (False, True), (False, False),
                                                                          (False, True))]
    m = rt.manipulation_metrics(reach)
    assert m["reached_rate"] == 0.75 and m["reached_without_collision_rate"] == 0.5
    combined = [{"collided": False, "clearance": 0.1, "parts": {"avoid-obstacle": {}, "reach-left": {"reached": r}}}
                for r in (True, False)]
    assert rt.manipulation_metrics(combined)["reached_without_collision_rate"] == 0.5
    assert "reached_rate" not in rt.manipulation_metrics([{"collided": False, "clearance": 0.1}])  # avoid only


def test_reach_and_avoid_entries_store_most_of_their_prefilled_replay_by_default():
    """csql compose --correct fits C on the parents' stored transitions: with the explore pre-fill, avoid-obstacle's
    and reach-right's / reach-forward's whole replays, a random 25 000 of reach-left's 31 000 (what was measured)."""
    from composable_sql.training.algos import prepare

    prefill = get_task("explore").default_steps
    for name in ("reach-left", "reach-right", "reach-forward", "avoid-obstacle", "reach-left+avoid-obstacle"):
        tcfg = prepare(name)[3]
        assert tcfg.state_sample == rt.STATE_SAMPLE == 25_000
        assert tcfg.state_sample >= (tcfg.steps + prefill) * (0.8 if "reach-left" in name else 1.0), name
    steps = [get_task(t).default_steps for t in ("reach-left", "avoid-obstacle", "reach-right")]
    assert steps == [16_000, 10_000, 8000]
    assert prepare("reach-left", overrides=["state_sample=10"])[3].state_sample == 10  # --set still wins


def test_reached_stays_true_after_leaving_the_region(envs):
    env = envs["reach-left"]
    infos = drive_until_success(env, [FORWARD] * 12)
    assert infos[-1]["success"] and infos[-1]["reached"] and not any(i["reached"] for i in infos[:-1])
    after = [env.step(-LEFT)[4] for _ in range(10)]  # back out to the right
    assert not after[-1]["success"] and after[-1]["reached"]
    env.reset(seed=0)
    assert env.step(np.zeros(3, np.float32))[4]["reached"] is False  # reset clears it


def test_a_combined_task_reports_reached_from_its_parts():
    env = make_env("avoid-obstacle+reach-left")  # the last info's top level is avoid's, which has no region
    env.reset(seed=0)
    infos = [env.step(a)[4] for a in [FORWARD] * 12 + [LEFT] * 30]  # in front of the column, then left
    assert "reached" not in infos[-1] and infos[-1]["parts"]["reach-left"]["reached"]
    m = rt.manipulation_metrics([infos[-1], infos[0]])
    assert m["reached_rate"] == 0.5 and m["reached_without_collision_rate"] == 0.5 and m["collision_rate"] == 0.0
    env.close()
