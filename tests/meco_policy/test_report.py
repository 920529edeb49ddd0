"""Report pieces that need no trained run: the CAN-path table and the README block replacement."""
import json

from meco_policy.pipeline.report_tables import can_path_table
from meco_policy.report import END_MARK, START_MARK, replace_block


def _write(path, doc):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc))


def test_can_path_table_pairs_each_can_run_with_the_gym_result_of_its_task(tmp_path):
    run = tmp_path / "stack-meco"
    _write(run / "eval" / "MecoStackCubes-v0" / "results.json",
           {"env": "MecoStackCubes-v0", "success_rate": {"mean": 60.0, "per_episode": [1, 1, 1, 0, 0]},
            "progress_rate": {"mean": 70.0, "per_episode": [1, 1, 1, 0.5, 0]}})
    _write(run / "can_sim" / "stack.json",
           {"task": "stack", "randomized": False, "success_rate": 50.0,
            "episodes": [{"end": "task success", "progress": 1.0, "loop_hz": 500.0, "loop_p99_period_error_ms": 0.1,
                          "loop_cycles": 1000, "missed_feedback_cycles": 0}] * 2
            + [{"end": "safety stop: over-current for 20 cycles: 4", "progress": 0.5, "loop_hz": 480.0,
                "loop_p99_period_error_ms": 0.4, "loop_cycles": 500, "missed_feedback_cycles": 3}] * 2})
    _write(run / "can_sim" / "sort-randomized.json",
           {"task": "sort", "randomized": True, "success_rate": 25.0, "episodes": [{}] * 4})
    lines = can_path_table([run]).splitlines()
    assert ("| stack-meco | MecoStackCubes-v0 | 5 | 60.0 | 70.0 | 4 | 50.0 | 75.0 | -10.0 | "
            "2x task success, 2x safety stop: over-current | "
            "490 Hz, p99 error <= 0.40 ms, missed feedback 6 of 3000 cycles |") in lines
    assert "| stack-meco | MecoSortCubesRandomized-v0 | -- | -- | -- | 4 | 25.0 | -- | -- | 4x ? | -- |" in lines


def test_can_path_table_compares_gym_and_can_on_the_same_seeds(tmp_path):
    run = tmp_path / "r"
    _write(run / "eval" / "MecoStackCubes-v0" / "results.json",
           {"config": {"seed": 100}, "success_rate": {"mean": 40.0, "per_episode": [0, 0, 100, 100, 0]},
            "progress_rate": {"mean": 50.0, "per_episode": [0, 50, 100, 100, 0]}})
    _write(run / "can_sim" / "stack.json",  # seeds 102, 103: the Gym run's third and fourth episodes
           {"task": "stack", "randomized": False, "seed": 102, "success_rate": 50.0,
            "episodes": [{"end": "task success", "progress": 1.0}, {"end": "max-seconds", "progress": 0.0}]})
    assert "| r | MecoStackCubes-v0 | 2 | 100.0 | 100.0 | 2 | 50.0 | 50.0 | -50.0 |" in can_path_table([run])
    _write(run / "can_sim" / "stack.json",  # seeds 104..105 run past the Gym run's last: all Gym episodes
           {"task": "stack", "randomized": False, "seed": 104, "success_rate": 50.0,
            "episodes": [{"end": "task success", "progress": 1.0}, {"end": "max-seconds", "progress": 0.0}]})
    assert "| r | MecoStackCubes-v0 | 5 | 40.0 | 50.0 | 2 | 50.0 | 50.0 | +10.0 |" in can_path_table([run])


def test_can_path_table_is_absent_without_can_runs(tmp_path):
    assert can_path_table([tmp_path]) is None


def test_replace_block_keeps_the_text_around_the_markers():
    text = f"head\n{START_MARK}\nold\n{END_MARK}\ntail\n"
    assert replace_block(text, "new") == f"head\n{START_MARK}\nnew\n{END_MARK}\ntail\n"
    assert replace_block("plain", "new").endswith(f"{START_MARK}\nnew\n{END_MARK}\n")


def test_can_replay_table_has_one_row_per_replay_file_with_the_gap():
    from meco_policy.pipeline.report_tables import can_replay_table

    doc = {"env_id": "MecoStackCubes-v0", "gym_success_rate": 100.0, "can_success_rate": 75.0,
           "episodes": [{"can_end": "task success"}] * 3 + [{"can_end": "max-seconds"}]}
    lines = can_replay_table([doc, {**doc, "env_id": "MecoSortCubes-v0", "can_success_rate": 100.0}]).splitlines()
    assert lines[2] == "| MecoStackCubes-v0 | 4 | 100 | 75 | -25 | 3x task success, 1x max-seconds |"
    assert lines[3].startswith("| MecoSortCubes-v0 | 4 | 100 | 100 | +0 |")


def _fake_run(root, name, overrides, sr, ensemble=None, lr=1e-3):
    run = root / name
    (run / "eval" / "MecoStackCubes-v0").mkdir(parents=True)
    cfg = {"env": "MecoStackCubes-v0", "variant": "fastwam", "preset": "tiny", "lr": lr, "steps": 100,
           "out": str(run), "model_overrides": json.dumps(overrides)}
    (run / "train_config.json").write_text(json.dumps(cfg))
    (run / "metrics.jsonl").write_text(json.dumps({"step": 100, "elapsed_s": 120.0, "loss": 0.5}) + "\n")
    per = [1.0] * sr + [0.0] * (10 - sr)
    res = {"env": "MecoStackCubes-v0", "config": {"env": "MecoStackCubes-v0", "ensemble_decay": ensemble,
                                                  "n_action_steps": None},
           "success_rate": {"mean": 10.0 * sr, "per_episode": per}, "progress_rate": {"mean": 50.0},
           "corrections": {"mean": 0.1}, "completion_time": {"mean": None}}
    (run / "eval" / "MecoStackCubes-v0" / "results.json").write_text(json.dumps(res))
    return run


def test_closed_loop_summary_keeps_a_row_per_run_and_per_evaluation_input(tmp_path):
    from meco_policy.pipeline.report_tables import collect_eval_results, summary_table

    first, second = _fake_run(tmp_path, "s0", {}, sr=7), _fake_run(tmp_path, "s1", {}, sr=3)
    priv = json.loads((first / "eval" / "MecoStackCubes-v0" / "results.json").read_text())
    priv["config"]["object_source"] = "privileged"
    priv["success_rate"]["mean"] = 90.0
    _write(first / "eval" / "MecoStackCubes-v0-priv" / "results.json", priv)
    memory = json.loads((first / "eval" / "MecoStackCubes-v0" / "results.json").read_text())
    memory["config"]["cube_memory"] = True
    memory["success_rate"]["mean"] = 80.0
    _write(first / "eval" / "MecoStackCubes-v0-memory" / "results.json", memory)
    follow = json.loads(json.dumps(memory))
    follow["config"]["follow_grasp"] = True
    follow["success_rate"]["mean"] = 60.0
    _write(first / "eval" / "MecoStackCubes-v0-memory-follow" / "results.json", follow)
    anchor = json.loads(json.dumps(memory))
    anchor["config"]["anchor_grasp"] = True
    anchor["success_rate"]["mean"] = 50.0
    _write(first / "eval" / "MecoStackCubes-v0-memory-anchor" / "results.json", anchor)
    labels = list(collect_eval_results([first, second])["MecoStackCubes-v0"])
    assert labels == ["fastwam (s0, train MecoStackCubes-v0)", "fastwam (s0, train MecoStackCubes-v0), cube memory",
                      "fastwam (s0, train MecoStackCubes-v0), cube memory anchored by the grasp",
                      "fastwam (s0, train MecoStackCubes-v0), cube memory following the grasp",
                      "fastwam (s0, train MecoStackCubes-v0), exact cube poses",
                      "fastwam (s1, train MecoStackCubes-v0)"]
    rows = summary_table(collect_eval_results([first, second])).splitlines()[2:]
    assert [r.split(" | ")[3] for r in rows] == ["70.0", "80.0", "50.0", "60.0", "90.0", "30.0"]


def test_recipe_table_names_the_lever_each_row_moved(tmp_path):
    from meco_policy.pipeline.report_tables import recipe_table

    base = _fake_run(tmp_path, "a", {}, sr=2)
    head = _fake_run(tmp_path, "b", {"loss.state": 1.0}, sr=5)
    ens = _fake_run(tmp_path, "c", {}, sr=3, ensemble=0.05, lr=3e-4)
    rows = recipe_table([base, head, ens]).splitlines()[2:]
    assert rows[0].startswith("| a | baseline |") and "| 20 |" in rows[0]
    assert "loss.state=1.0" in rows[1] and "| 50 |" in rows[1]
    assert "ensemble_decay=0.05" in rows[2] and "lr=0.0003" in rows[2] and "loss.state" not in rows[2]


def test_recipe_table_reads_a_field_a_run_predates_as_its_default(tmp_path):
    from meco_policy.pipeline.report_tables import recipe_table

    old = _fake_run(tmp_path, "old", {}, sr=2)  # its train_config.json has no place_noise_m / action_windows
    new = _fake_run(tmp_path, "new", {}, sr=2)
    cfg = json.loads((new / "train_config.json").read_text())
    (new / "train_config.json").write_text(json.dumps({**cfg, "place_noise_m": 0.0, "action_windows": 0}))
    moved = _fake_run(tmp_path, "moved", {}, sr=2)
    (moved / "train_config.json").write_text(json.dumps({**cfg, "out": str(moved), "action_windows": 8}))
    rows = recipe_table([old, new, moved]).splitlines()[2:]
    assert rows[1].startswith("| new | baseline |")
    assert "action_windows=8" in rows[2] and "place_noise_m" not in rows[2]


def test_recipe_table_and_ladder_name_the_expert_version_of_the_data(tmp_path):
    from meco_policy.pipeline.report_tables import ladder_table, recipe_table

    old = _fake_run(tmp_path, "old", {}, sr=2)  # no dataset.json: trained before versions were recorded
    new = _fake_run(tmp_path, "new", {}, sr=8)
    _write(new / "dataset.json", {"dataset": "d", "episodes": 10, "expert_version": 2})
    rows = recipe_table([old, new]).splitlines()[2:]
    assert rows[0].startswith("| old | baseline |") and rows[1].startswith("| new | demos=10, expert_version=2 |")
    ladder = ladder_table([], [old, new])
    assert "| pixels + joints | 100 steps, 2 min, expert v1 |" in ladder
    assert "| pixels + joints | 100 steps, 2 min, expert v2, 10 demos |" in ladder  # not the usual 1000


def test_recipe_settings_prefer_the_policys_effective_config():
    from meco_policy.pipeline.report_tables import eval_recipe

    old = {"config": {"env": "E", "ensemble_decay": None, "n_action_steps": None}}
    assert eval_recipe(old) == {"n_action_steps": 8, "ensemble_decay": None, "object_source": "pixels",
                                "noise_scale": 1.0, "num_inference_steps": 10, "cube_memory": False,
                                "follow_grasp": False, "anchor_grasp": False, "env": "E"}
    new = {**old, "policy_config": {"n_action_steps": 8, "ensemble_decay": 0.02, "object_source": "pixels",
                                    "noise_scale": 0.0, "num_inference_steps": 20, "cube_memory": True}}
    assert eval_recipe(new) == {"n_action_steps": 8, "ensemble_decay": 0.02, "object_source": "pixels",
                                "noise_scale": 0.0, "num_inference_steps": 20, "cube_memory": True,
                                "follow_grasp": False, "anchor_grasp": False, "env": "E"}


def test_demo_verdict_names_the_closest_command_when_short():
    from meco_policy.demo import DEMO_TARGET_SR, verdict

    assert "at or above" in verdict(DEMO_TARGET_SR, 6)
    short = verdict(0.0, 6)
    assert "measured SR 0.0% over 6 episodes" in short and "`python -m meco_policy.train` with its defaults" in short


def test_demo_arm_outcome_counts_successes_on_their_seeds(tmp_path):
    from meco_policy.demo import arm_outcome

    results = tmp_path / "run_arm.json"
    log = tmp_path / "run_arm.log"
    assert "no results written" in arm_outcome(2, results, log, 100010)
    eps = [{"success": False, "end": "max-seconds"}, {"success": True, "end": "task success"},
           {"success": False, "end": "max-seconds"}]
    results.write_text(json.dumps({"episodes": eps}))
    line = arm_outcome(0, results, log, 100010)
    assert line.startswith("1 of 3 episodes succeeded (held-out seeds 100010..100012; success on 100011)")
    assert "max-seconds, task success" in line and "exit code 0" in line
    results.write_text(json.dumps({"episodes": eps[:1]}))
    assert arm_outcome(0, results, log, 7).startswith("0 of 1 episodes succeeded (held-out seeds 7..7)")


def test_ladder_orders_expert_privileged_fastwam_meco_and_keeps_only_the_clean_1000_demo_mlp(tmp_path):
    from meco_policy.pipeline.report_tables import ladder_table

    def mlp(demos, noise, sr):
        return {"success_rate": sr, "progress_rate": sr, "corrections": 0.0, "demos": demos, "noise": noise,
                "train_s": 600.0, "train_steps": 16000}
    doc = {"env_id": "MecoStackCubes-v0", "eval_seeds": [1000000, 1000049], "episodes": 50,
           "rows": {"expert": {"success_rate": 100.0, "progress_rate": 100.0, "corrections": 0.0, "demos": None},
                    "privileged-300": mlp(300, 0.0, 84.0), "privileged-1000": mlp(1000, 0.0, 96.0),
                    "privileged-1000-noise": mlp(1000, 1.0, 99.0)}}
    meco = _fake_run(tmp_path, "m", {}, sr=3, ensemble=0.02)
    cfg = json.loads((meco / "train_config.json").read_text())
    (meco / "train_config.json").write_text(json.dumps({**cfg, "variant": "meco"}))
    fast = _fake_run(tmp_path, "f", {}, sr=5, ensemble=0.02)
    (fast / "localiser_log.json").write_text(json.dumps({"train_s": 1800.0, "held_out_mm": {"mean": 3.75}}))
    rows = ladder_table([doc], [meco, fast]).splitlines()[2:6]
    assert [r.split(" | ")[1] for r in rows] == ["expert", "privileged MLP", "fastwam (f)", "meco (m)"]
    assert "| 96 |" in rows[1]  # the clean 1000-demonstration MLP, not the 300 or the noisy one
    assert "localiser 30 min, 3.8 mm" in rows[2] and "| 50 |" in rows[2] and "| 30 |" in rows[3]
    newer = {**doc, "expert_version": 2, "rows": {"privileged-1000": mlp(1000, 0.0, 98.0)}}
    both = ladder_table([doc, newer], []).splitlines()[2:]
    assert "| 16000 steps, 10 min, expert v1 |" in both[1] and "| 96 |" in both[1]
    assert "| 16000 steps, 10 min, expert v2 |" in both[2] and "| 98 |" in both[2]  # other data: not deduplicated


def test_ladder_names_an_evaluation_run_off_the_policy_defaults(tmp_path):
    from meco_policy.pipeline.report_tables import ladder_table

    run = _fake_run(tmp_path, "r", {}, sr=6, ensemble=0.05)
    assert "| fastwam (r, ensemble_decay=0.05) |" in ladder_table([], [run])


def test_learnability_table_names_the_expert_version_of_each_file():
    from meco_policy.pipeline.report_tables import learnability_table

    row = {"success_rate": 96.0, "progress_rate": 98.0, "corrections": 0.0, "demos": 1000, "noise": 0.0,
           "train_s": 600.0, "train_steps": 16000}
    old = {"env_id": "MecoStackCubes-v0", "eval_seeds": [1000000, 1000049], "episodes": 50,
           "rows": {"privileged-1000": row}}
    new = {**old, "expert_version": 2, "rows": {"privileged-1000": {**row, "success_rate": 98.0}}}
    lines = learnability_table([old, new]).splitlines()
    assert lines[2].startswith("| MecoStackCubes-v0 | privileged MLP | 1 | 1000 | 0 | 96 |")
    assert lines[3].startswith("| MecoStackCubes-v0 | privileged MLP | 2 | 1000 | 0 | 98 |")
