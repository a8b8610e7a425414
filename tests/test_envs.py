"""The MetaWorld suite: real MuJoCo, headless rendering, experts, failures, LeRobot output."""

import numpy as np
import pytest

pytestmark = pytest.mark.slow
pytest.importorskip("gymnasium", reason="the MetaWorld suite needs the [sim] extra")
from open_liv.envs import metaworld as mw  # noqa: E402

mw.select_gl_backend()  # before anything imports mujoco
pytest.importorskip("metaworld", reason="the MetaWorld suite needs the [sim] extra")

from open_liv.cli import main  # noqa: E402
from open_liv.data import open_dataset  # noqa: E402
from open_liv.envs.demos import DemoConfig, generate  # noqa: E402
from open_liv.tasks import TASKS, get_task  # noqa: E402


@pytest.fixture(scope="module")
def env():
    e = mw.make_env("drawer-open", size=64, seed=3)
    yield e
    e.close()


def test_task_table():
    from metaworld.policies import ENV_POLICY_MAP

    required = {"drawer-open", "drawer-close", "faucet-open", "faucet-close", "button-press", "door-open",
                "window-open", "window-close", "push", "pick-place"}
    assert required <= set(TASKS)
    instructions = [t.instruction for t in TASKS.values()]
    assert len(set(instructions)) == len(instructions)
    for task in TASKS.values():
        assert task.env_name in ENV_POLICY_MAP
        assert len(set(task.paraphrases)) >= 3 and task.instruction not in task.paraphrases
        assert not set(task.paraphrases) & set(instructions)
    assert get_task("push-v3").name == "push"
    with pytest.raises(ValueError, match="unknown MetaWorld task 'fly'"):
        get_task("fly")


def test_render_size_and_corner_camera_rotated_by_180_degrees(env):
    env.reset()
    image = env.render()
    assert image.shape == (64, 64, 3) and image.dtype == np.uint8 and image.std() > 10
    env.renderer.update_scene(env.env.data, camera="corner")
    raw = env.renderer.render()
    assert np.array_equal(image, raw[::-1, ::-1])  # both axes, not one
    top = mw.make_env("drawer-open", size=32, camera="topview")
    top.reset()
    top.renderer.update_scene(top.env.data, camera="topview")
    assert np.array_equal(top.render(), top.renderer.render())  # other cameras are not flipped
    top.close()


def test_corner_view_is_upright(env):
    """The red Sawyer arm stands on the right, the wooden table lies below: a one-axis flip fails."""
    env.reset()
    img = env.render().astype(int)
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    red = (r > 120) & (g < 60) & (b < 60)
    wood = (r > 90) & (g > 50) & (g < 120) & (b < 80) & (r - b > 40) & ~red
    assert red.sum() > 50 and wood.sum() > 100
    red_y, red_x = np.nonzero(red)
    wood_y, _ = np.nonzero(wood)
    assert red_x.mean() > 0.6 * 64  # right (a left-right flip puts the arm on the left)
    assert red_y.mean() < wood_y.mean() and wood_y.mean() > 0.55 * 64  # table below (an up-down flip: above)


def test_frames_change_as_the_arm_moves(env):
    obs, _ = env.reset()
    first = env.render()
    policy = mw.expert_policy("drawer-open")
    for _ in range(20):
        obs, *_ = env.step(policy.get_action(obs))
    assert np.abs(env.render().astype(int) - first.astype(int)).mean() > 1.0


@pytest.mark.parametrize("task", sorted(TASKS))
def test_expert_succeeds_over_seeds(task):
    policy = mw.expert_policy(task)
    successes = 0
    for seed in (0, 1):
        e = mw.make_env(task, size=16, seed=seed)
        obs, _ = e.reset()
        for _ in range(e.max_path_length):
            obs, _, _, truncated, info = e.step(policy.get_action(obs))
            if info["success"] or truncated:
                break
        successes += bool(info["success"])
        e.close()
    assert successes == 2, f"{task}: the scripted expert succeeded in {successes} of 2 seeds"


def test_fast_renderer_looks_like_the_default_one():
    import metaworld

    fast = mw.make_env("drawer-open", size=96, seed=0)
    bench = metaworld.MT1("drawer-open-v3", seed=0)
    default = bench.train_classes["drawer-open-v3"](render_mode="rgb_array", camera_name="corner", width=96,
                                                   height=96)
    default.set_task(bench.train_tasks[0])
    default.reset()
    fast.env.set_task(bench.train_tasks[0])  # the same placement in both
    fast.env.reset()
    reference = default.render()[::-1, ::-1]
    difference = np.abs(fast.render().astype(int) - reference.astype(int)).mean()
    assert difference < 12, difference  # shadows, reflections and multisampling off: close, not equal
    default.close()
    fast.close()


def test_unknown_camera(env):
    with pytest.raises(ValueError, match="unknown camera 'ceiling'; MetaWorld cameras: .*corner"):
        mw.make_env("drawer-open", camera="ceiling")


def test_placements_are_seeded_and_differ_per_episode():
    def placements(seed):
        e = mw.make_env("button-press", size=16, seed=seed)
        out = []
        for _ in range(3):
            e.reset()
            out.append(np.array(e.env._last_rand_vec))
        e.close()
        return out

    a, b, c = placements(1), placements(1), placements(2)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert not np.array_equal(a[0], a[1])
    assert not np.array_equal(a[0], c[0])


def test_state_restore_repeats_steps_exactly(env):
    obs, _ = env.reset()
    policy = mw.expert_policy("drawer-open")
    for _ in range(10):
        obs, *_ = env.step(policy.get_action(obs))
    snapshot = env.get_state()
    actions = [np.random.default_rng(i).uniform(-1, 1, 4) for i in range(5)]
    first = [env.step(a) for a in actions]
    image = env.render()
    env.set_state(snapshot)
    second = [env.step(a) for a in actions]
    for (o1, r1, *_rest1, i1), (o2, r2, *_rest2, i2) in zip(first, second):
        assert np.array_equal(o1, o2) and r1 == r2 and i1["success"] == i2["success"]
    assert np.array_equal(env.render(), image)
    env.reset()
    with pytest.raises(ValueError, match="another episode"):
        env.set_state(snapshot)


def test_bad_mujoco_gl_is_a_clear_error():
    import os
    import subprocess
    import sys

    env = {**os.environ, "MUJOCO_GL": "no-such-backend"}
    result = subprocess.run([sys.executable, "-c", "from open_liv.envs.metaworld import make_env; "
                             "make_env('drawer-open')"], env=env, capture_output=True, text=True, timeout=120)
    assert result.returncode != 0
    assert "MUJOCO_GL=no-such-backend does not work here" in result.stderr
    assert "setup_system.sh" in result.stderr


def test_an_env_renders_after_the_scripted_expert_was_loaded_first():
    """Loading an expert imports metaworld (and so mujoco): it must pick the GL backend first, or the
    process's first env refuses to render (the LCBC study's parent process hit this)."""
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    code = ("from open_liv.envs.metaworld import MetaWorldEnv, expert_policy; expert_policy('button-press'); "
            "e = MetaWorldEnv('button-press', size=16); e.reset(seed=0); print(e.render().shape); e.close()")
    result = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=180)
    assert result.returncode == 0, result.stderr[-2000:]
    assert "(16, 16, 3)" in result.stdout


def test_backend_failure_says_what_to_install(monkeypatch):
    import sys

    monkeypatch.delenv("MUJOCO_GL", raising=False)
    from open_liv.envs import rendering

    monkeypatch.setattr(rendering, "_CHOSEN", None)
    with pytest.raises(RuntimeError, match="mujoco was imported before"):
        rendering.select_gl_backend()
    monkeypatch.delitem(sys.modules, "mujoco")  # as in a fresh process
    monkeypatch.setattr(rendering, "BACKENDS", ("no-such-backend",))
    with pytest.raises(RuntimeError, match="no headless OpenGL backend.*setup_system.sh"):
        rendering.select_gl_backend()


def test_demos_write_a_lerobot_dataset_with_success_labels(tmp_path):
    config = DemoConfig(out=tmp_path / "demos", tasks=["button-press"], episodes=1, failures=2, size=48,
                        noise=0.1, max_steps=200, failure_steps=30)
    summary = generate(config, progress=False)
    assert summary.expert["button-press"] == [True] and summary.failures["button-press"] == 2
    ds = open_dataset(tmp_path / "demos")
    assert ds.format == "lerobot-v3.0" and ds.camera == "observation.images.corner" and ds.problems == []
    assert [e.text for e in ds.episodes] == ["press the button"] * 3
    assert [e.success for e in ds.episodes] == [True, False, False]
    assert [e.kind for e in ds.episodes] == ["expert", "random", "other-expert"]  # mixed failures alternate
    assert [e.length for e in ds.episodes][1:] == [30, 30]
    expert = ds.episodes[0]
    flags = expert.fields["success"]
    first = int(np.argmax(flags))
    assert expert.length == first + 1 + config.steps_after_success  # stops a few steps after success
    assert expert.fields["state"].shape == (expert.length, 18) and expert.fields["action"].shape == (expert.length, 4)
    assert np.abs(expert.fields["action"]).max() <= 1.0
    frames = ds.read_frames(0, [0, expert.length - 1])
    assert frames.shape == (2, 48, 48, 3) and not np.array_equal(frames[0], frames[1])
    # read back without open-liv's reader: pyarrow rows and timestamps, PyAV frame count
    import pyarrow.parquet as pq

    from open_liv.data.video import probe

    table = pq.read_table(tmp_path / "demos/data/chunk-000/file-000.parquet")
    lengths = [e.length for e in ds.episodes]
    assert table.num_rows == sum(lengths)
    ts = table.column("timestamp").to_numpy()
    fi = table.column("frame_index").to_numpy()
    np.testing.assert_allclose(ts, fi / 80, atol=1e-6)
    video = probe(tmp_path / "demos/videos/observation.images.corner/chunk-000/file-000.mp4")
    assert video.frames == sum(lengths) and video.fps == 80
    assert video.duration_s == pytest.approx(sum(lengths) / 80, abs=1e-6)
    held = DemoConfig(out=tmp_path / "h", tasks=["button-press"], split="heldout")
    from open_liv.envs.demos import _seed

    assert _seed(held, "button-press") != _seed(config, "button-press")


def test_cli_demos(tmp_path, capsys):
    code = main(["demos", "metaworld", "--tasks", "drawer-close,button-press", "--episodes", "1", "--size", "32",
                 "--max-steps", "150", "--out", str(tmp_path / "d")])
    assert code == 0
    out = capsys.readouterr().out
    assert "drawer-close" in out and "button-press" in out and "2 episodes" in out and "frames/s" in out


def test_parallel_workers_write_the_same_dataset(tmp_path, monkeypatch):
    from open_liv.envs import demos

    kw = dict(tasks=["drawer-close,button-press"], episodes=1, failures=1, size=32, max_steps=30, failure_steps=10)
    names = ["drawer-close", "button-press"]

    # what each run's writer was handed, recorded as `generate` draws it: the parent's own simulation
    # (task_episodes, workers=1) and the worker processes' (_parallel_episodes, workers=2)
    serial, parallel = [], []
    real_task_episodes, real_parallel = demos.task_episodes, demos._parallel_episodes

    def recorded_task_episodes(config, name):
        for kind, episode in real_task_episodes(config, name):
            serial.append((name, kind, episode))
            yield kind, episode

    def recorded_parallel(config, tasks, workers, bar):
        assert workers == 2 and tasks == names
        for item in real_parallel(config, tasks, workers, bar):
            parallel.append(item)
            yield item

    # the parent's functions only: the spawned workers import demos afresh and run the real ones
    monkeypatch.setattr(demos, "task_episodes", recorded_task_episodes)
    monkeypatch.setattr(demos, "_parallel_episodes", recorded_parallel)
    one = generate(DemoConfig(out=tmp_path / "one", workers=1, **kw), progress=False)
    two = generate(DemoConfig(out=tmp_path / "two", workers=2, **kw), progress=False)
    # worker processes simulate and render exactly what the parent would, yielded in task order
    assert [(n, k) for n, k, _ in serial] == [(n, k) for n, k, _ in parallel] and len(serial) == 4
    for (_, _, a), (_, _, b) in zip(serial, parallel):
        assert all(np.array_equal(x, y) for x, y in zip(a, b))  # frames, states, actions, success
    assert one == two and one.frames > 0
    parquet = {root: {p.relative_to(root): p.read_bytes() for p in sorted(root.rglob("*.parquet"))}
               for root in (tmp_path / "one", tmp_path / "two")}
    assert parquet[tmp_path / "one"] == parquet[tmp_path / "two"] and len(parquet[tmp_path / "one"]) >= 3
    # the mp4s hold the same frames up to x264, which is not always bit-reproducible in a process
    # that has rendered with Mesa (about 1 run in 10 here, also with one encoder thread)
    a, b = open_dataset(tmp_path / "one"), open_dataset(tmp_path / "two")
    assert len(a) == len(b) == 4
    for i in range(len(a)):
        fa, fb = (d.read_frames(i, range(d.episodes[i].length)).astype(float) for d in (a, b))
        assert np.abs(fa - fb).mean() < 2.0, i  # measured up to 0.9 when they differ


def test_mt1_placements_walk_metaworlds_own_list(tmp_path):
    """A held-out set drawn another way: each episode starts at MetaWorld's MT1(env, seed=1) placement k."""
    import metaworld

    config = DemoConfig(out=tmp_path / "mt1", tasks=["drawer-close"], episodes=2, failures=1, size=32,
                        max_steps=20, failure_steps=5, placements="mt1", workers=1)
    generate(config, progress=False)
    ds = open_dataset(tmp_path / "mt1")
    benchmark = metaworld.MT1("drawer-close-v3", seed=1)
    for k, ep in enumerate(ds.episodes):
        env = benchmark.train_classes["drawer-close-v3"]()
        env.set_task(benchmark.train_tasks[k])
        obs, _ = env.reset()
        np.testing.assert_allclose(ep.fields["state"][0], obs[:18], atol=1e-6)
        env.close()
    seeded = DemoConfig(out=tmp_path / "seeded", tasks=["drawer-close"], episodes=2, size=32, max_steps=20,
                        split="heldout", workers=1)
    generate(seeded, progress=False)
    other = open_dataset(tmp_path / "seeded")
    assert not np.allclose(other.episodes[0].fields["state"][0], ds.episodes[0].fields["state"][0])


def test_the_placement_seed_ranges_are_disjoint_and_each_use_stays_in_its_own():
    """One table (envs.placements) holds every simulator use's seeds; no two ranges overlap, and a seed
    that would leave its range (and reuse another split's placements) is refused."""
    import itertools
    import zlib

    from open_liv.envs import placements as pl
    from open_liv.envs.placements import PLACEMENT_RANGES, bc_eval_seeds, demo_seed, planning_seed

    for (a, ra), (b, rb) in itertools.combinations(PLACEMENT_RANGES.items(), 2):
        assert ra.stop <= rb.start or rb.stop <= ra.start, (a, b)
    crc = zlib.crc32(b"button-press") % 100_000
    assert demo_seed("train", 0, "button-press") == crc  # the values the committed studies used
    assert demo_seed("heldout", 2, "button-press") == 1_000_003 + 2 + crc
    assert planning_seed(1, 7) == 3_000_017 + 10_000 + 7
    assert bc_eval_seeds("button-press", 2) == [5_000_011 + crc * 100, 5_000_011 + crc * 100 + 1]
    for task in ("drawer-open", "door-open", "push"):
        assert demo_seed("train", 0, task) in PLACEMENT_RANGES["demos/train"]
        assert all(s in PLACEMENT_RANGES["bc-eval"] for s in bc_eval_seeds(task, 100, offset=99))
    assert pl.rl_train_seed(2, 5) == 15_100_011 + 2_000_000 + 5 and pl.rl_eval_seeds(2, placement_set=3) == [
        115_103_011, 115_103_012]  # the held-out RL placements the study's runs were scored on
    assert pl.rl_train_seed(99, 999_999) in PLACEMENT_RANGES["rl/train"]
    with pytest.raises(ValueError, match="outside its range"):
        planning_seed(200, 0)
    with pytest.raises(ValueError, match="outside its range"):
        pl.rl_train_seed(100, 0)
    with pytest.raises(ValueError, match="outside its range"):
        pl.rl_eval_seeds(1, placement_set=100)
    with pytest.raises(ValueError, match="outside its range"):
        demo_seed("train", 1_000_000, "button-press")


@pytest.mark.parametrize("task, sites", [("drawer-open", 1), ("door-open", 1), ("faucet-open", 2),
                                         ("button-press", 0)])
def test_hiding_the_goal_marker_changes_pixels_not_physics(task, sites):
    """MetaWorld draws a green goal sphere (a cue the words should give): goal_marker=False hides those
    sites and nothing else; the simulation, observations and rewards stay bit-equal."""
    shown, hidden = mw.MetaWorldEnv(task, size=64), mw.MetaWorldEnv(task, size=64, goal_marker=False)
    try:
        assert len(mw.goal_sites(hidden.env.model)) == sites
        obs = [env.reset(seed=11)[0] for env in (shown, hidden)]
        np.testing.assert_array_equal(*obs)
        action = np.array([0.3, -0.2, 0.1, 0.5])
        steps = [env.step(action) for env in (shown, hidden)]
        np.testing.assert_array_equal(steps[0][0], steps[1][0])
        assert steps[0][1] == steps[1][1]
        a, b = shown.render(), hidden.render()
        if sites == 0:
            np.testing.assert_array_equal(a, b)
        else:
            differ = np.any(a != b, axis=-1)
            greenish = (a[..., 1].astype(int) - a[..., [0, 2]].max(axis=-1)) > 40
            assert 0 < differ.sum() < 0.02 * differ.size  # a few pixels: the marker's
            assert greenish[differ].mean() > 0.5 and not ((b[..., 1].astype(int) - b[..., [0, 2]].max(axis=-1))
                                                           > 40)[differ].any()
    finally:
        shown.close()
        hidden.close()


def test_demos_record_a_hidden_goal_marker_and_bc_rolls_out_the_same_way(tmp_path):
    from open_liv.policy import BCConfig, train_bc

    config = DemoConfig(out=tmp_path / "demos", tasks=["drawer-open"], episodes=1, size=32, max_steps=150,
                        hide_goal_marker=True, workers=1)
    generate(config, progress=False)
    ds = open_dataset(tmp_path / "demos")
    assert ds.render_info["render.goal_marker"] is False
    plain = tmp_path / "plain"
    generate(DemoConfig(out=plain, tasks=["drawer-open"], episodes=1, size=32, max_steps=150, workers=1),
             progress=False)
    assert open_dataset(plain).render_info["render.goal_marker"] is True
    hidden, marked = ds.read_frames(0, [0]), open_dataset(plain).read_frames(0, [0])
    assert not np.array_equal(hidden, marked)  # the same placement, drawn with and without the sphere
    run = tmp_path / "bc"
    train_bc(BCConfig(data=tmp_path / "demos", out=run, no_image=True, steps=2, checkpoint_every=2, progress=False,
                      encoder={"model": "tiny-rn"}))
    import json

    assert json.loads((run / "policy.json").read_text())["goal_marker"] is False
