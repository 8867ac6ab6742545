"""sims.reference_agents: the shortest-path follower reaches every feasible goal of real
episodes (DistanceToGoal within the success distance when it stops, never bumping, on paths
close to the geodesic), and the random agent draws the four actions uniformly."""
import jax
import jax.numpy as jnp
import numpy as np

from sims import episodes
from sims import reference_agents as ref
from sims.navgrid import distance_at
from sims.objectnav import ObjectNav
from sims.world import STOP, World, step_pose

SUCCESS = 0.1  # habitat ObjectNav, m
STEPS = 160


def test_gt_path_reaches_every_goal_without_bumping():
    cfg = episodes.EpisodeConfig(episodes_per_house=2)
    eps = episodes.make_episodes("hm3d-like", 1, [0, 1, 2], cfg)
    ok = np.flatnonzero(eps.feasible)
    assert ok.size >= 4
    cfg = cfg.for_split("hm3d-like")
    res = cfg.nav.resolution
    houses = jax.tree.map(lambda v: v[eps.house_index[ok]], eps.houses)
    model, axes = World(cfg.house).batched_model(houses)

    def follow(model, field, origin, pose):
        def body(carry, _):
            pose, done = carry
            action = ref.gt_path_action(model, field, origin, res, pose, SUCCESS)
            action = jnp.where(done, STOP, action)
            new, blocked = step_pose(model, pose, action)
            step = jnp.linalg.norm(new[:2] - pose[:2])
            return (new, done | (action == STOP)), (step, blocked, done)
        (pose, done), (steps, blocked, _) = jax.lax.scan(body, (pose, jnp.bool_(False)), None,
                                                           STEPS)
        return pose, done, steps.sum(), blocked.any(), distance_at(field, pose[:2], origin, res)

    run = jax.jit(jax.vmap(follow, in_axes=(axes, 0, 0, 0)))
    origin = eps.houses.bounds[eps.house_index[ok], :2]
    pose, done, length, bumped, dtg = (np.asarray(x) for x in run(
        model, jnp.asarray(eps.goal_field[ok]), jnp.asarray(origin),
        jnp.asarray(eps.start_pose[ok])))
    assert done.all() and (dtg <= SUCCESS).all() and not bumped.any(), (done, dtg, bumped)
    d0 = eps.d0[ok]
    # 0.25 m steps on 30 deg headings: a little longer than the geodesic, never much
    assert (length <= 1.25 * d0 + 0.5).all(), (length, d0)


def test_random_action_is_uniform_over_the_four_actions():
    keys = jax.random.split(jax.random.PRNGKey(0), 8000)
    counts = np.bincount(np.asarray(jax.vmap(ref.random_action)(keys)), minlength=5)
    assert counts[4] == 0 and np.all(np.abs(counts[:4] - 2000) < 150), counts


def test_the_reference_agents_as_methods_of_a_run(tmp_path):
    """Through ``ofjax run``'s loop beside the method: gt_path succeeds on every episode and
    stops by itself; gt_semantics (the method until a goal is in view, then the shortest path)
    succeeds wherever the method does; a random agent's failures are read from its outcome,
    not from the frontiers of the agent stepping unheard beside it."""
    from experiments.eval import report, runner
    cfg = runner.RunConfig(episodes=4, method=("gt_path", "random_actions", "gt_semantics",
                                               "openfrontier"), max_steps=200,
                           plots=0, progress=False, out=str(tmp_path / "run"))
    runner.run(cfg)
    rows = report.read_jsonl(str(tmp_path / "run" / "results.jsonl"))
    gt = [r for r in rows if r["method"] == "gt_path"]
    rand = [r for r in rows if r["method"] == "random_actions"]
    assert len(gt) == len(rand) == 4
    assert all(r["success"] and r["num_steps"] < 200 and r["collisions"] == 0 for r in gt)
    assert all(r["failure_mode"] in ("success", "false_positive", "max_steps", "stuck")
               for r in rand)
    # the same episodes: a method that succeeds has seen a goal, from where gt_semantics
    # takes the shortest path
    sem = {r["episode_id"]: r for r in rows if r["method"] == "gt_semantics"}
    assert all(sem[r["episode_id"]]["success"] for r in rows
               if r["method"] == "openfrontier" and r["success"])
    # the ObjectNav env stepped by its oracle in a plain loop gives gt_path's rows (the same
    # physics and metrics; the camera does not steer it, so a small one does)
    env = ObjectNav(width=32, height=24, max_steps=200)
    state = jax.jit(jax.vmap(env.reset))(env.episodes(4),
                                         jax.random.split(jax.random.PRNGKey(0), 4))
    step, act = jax.jit(jax.vmap(env.step)), jax.jit(jax.vmap(env.oracle_action))
    while not bool(state.done.all()):
        state = step(state, act(state))
    got = jax.jit(jax.vmap(env.metrics))(state)
    ids = [i["episode_id"] for i in env.episode_info(4)]
    by_id = {r["episode_id"]: r for r in gt}
    for k in ("success", "spl", "soft_spl", "num_steps", "distance_to_goal", "path_length",
              "collisions"):
        np.testing.assert_allclose(np.asarray(got[k], np.float64),
                                   [by_id[i][k] for i in ids], rtol=1e-5, atol=1e-6, err_msg=k)
