"""An ablation run's stored result is reused only for the same settings and the same views
(pipeline.runner.ablation.run_key): a rerun with another SCR setting, or after the novel views were
rendered again, trains again instead of reporting a stale figure."""
import json

from pipeline.runner.ablation import _run_config, comparable, run_key
from pipeline.workspace.workspace import Workspace


def test_run_key_follows_the_scr_settings_the_evaluation_and_the_rendered_views(tmp_path):
    ws = Workspace(tmp_path / "ws")
    ws.root.mkdir(parents=True, exist_ok=True)
    ws.update_stage("capture", output_key="cap-1")
    ws.update_stage("render", output_key="views-1")
    cfg = {"scr": {"iterations": 6000, "hold_novel_until_gate": False}, "evaluate": {"ransac": "poselib"},
           "report": {"anything": 1}}
    key = run_key(ws, _run_config(cfg, "poi", 0, None))
    assert run_key(ws, _run_config(cfg, "poi", 0, None)) == key  # same run: the stored result is reused
    assert run_key(ws, _run_config({**cfg, "report": {"anything": 2}}, "poi", 0, None)) == key  # not read by a run
    others = [
        run_key(ws, _run_config(cfg, "poi", 1, None)),  # another seed
        run_key(ws, _run_config(cfg, "poa", 0, None)),  # another mode
        run_key(ws, _run_config(cfg, "poi_3dgs", 0, None)),  # poi on the raw renders
        run_key(ws, _run_config({**cfg, "scr": {**cfg["scr"], "hold_novel_until_gate": True}}, "poi", 0, None)),
        run_key(ws, _run_config({**cfg, "evaluate": {"ransac": "cv2"}}, "poi", 0, None)),
        run_key(ws, _run_config({**cfg, "scr": {**cfg["scr"], "warped_only": True}}, "poi", 0, None)),
    ]
    assert len(set(others + [key])) == len(others) + 1
    assert run_key(ws, _run_config(cfg, "por", 0, 100)) != run_key(ws, _run_config(cfg, "por", 0, 200))
    base = run_key(ws, _run_config(cfg, "base", 0, None))
    ws.update_stage("render", output_key="views-2")  # the views were rendered again (e.g. another refiner)
    assert run_key(ws, _run_config(cfg, "poi", 0, None)) != key
    assert run_key(ws, _run_config(cfg, "base", 0, None)) == base  # base does not read the novel views
    ws.update_stage("capture", output_key="cap-2")
    assert run_key(ws, _run_config(cfg, "base", 0, None)) != base


def test_a_refined_evaluation_follows_the_gaussian_model(tmp_path):
    """With evaluate.refine = "render" a run's figures also come from the Gaussian model (the reference
    views): a new model makes every stored result stale, base's too; without it the model is not read."""
    ws = Workspace(tmp_path / "ws")
    ws.root.mkdir(parents=True, exist_ok=True)
    for stage in ("capture", "gaussians", "render"):
        ws.update_stage(stage, output_key=f"{stage}-1")
    plain = {"scr": {"iterations": 10}, "evaluate": {"ransac": "poselib", "refine": "none"}}
    refined = {"scr": {"iterations": 10}, "evaluate": {"ransac": "poselib", "refine": "render"}}
    keys = {(c, m): run_key(ws, _run_config(cfg, m, 0, None))
            for c, cfg in (("plain", plain), ("refined", refined)) for m in ("base", "poi")}
    ws.update_stage("gaussians", output_key="gaussians-2")  # the model trained again; the views kept (say)
    for (c, m), key in keys.items():
        cfg = plain if c == "plain" else refined
        assert (run_key(ws, _run_config(cfg, m, 0, None)) == key) == (c == "plain"), (c, m)


def stage_workspace(tmp_path) -> Workspace:
    """A workspace whose capture and render stages are recorded, with the folders a run links."""
    ws = Workspace(tmp_path / "ws")
    ws.root.mkdir(parents=True, exist_ok=True)
    ws.update_stage("capture", output_key="cap-1")
    ws.update_stage("render", output_key="views-1")
    for folder in ("capture", "gaussians", "novel"):
        (ws.root / folder).mkdir()
    return ws


def test_a_result_stored_under_the_older_key_is_reused_once_and_rekeyed(tmp_path, monkeypatch):
    """Results stored before base stopped depending on the renders (key over capture and render)
    are still for these inputs: the ablation returns them without training and stores the new key;
    one whose older key does not match trains again."""
    from pipeline.runner import ablation

    ws = stage_workspace(tmp_path)
    cfg = {"scr": {"iterations": 10}, "evaluate": {"ransac": "poselib"}}
    run_cfg = _run_config(cfg, "base", 0, None)
    done = ws.root / "ablation" / "base_s0" / "result.json"
    done.parent.mkdir(parents=True)
    old = {"mode": "base", "seed": 0, "key": ablation.legacy_run_key(ws, run_cfg),
           "train": {"seconds": 1.0}, "eval": {"median_translation_cm": 2.49}}
    done.write_text(json.dumps(old))
    trained = []  # stand-ins that record whether training ran (what this test asserts); the real
    # training and evaluation of ablation runs are exercised in test_engine_ray.py
    monkeypatch.setattr(ablation.train_stage, "job", lambda ctx: trained.append(ctx) or {"seconds": 2.0})
    monkeypatch.setattr(ablation.evaluate_stage, "job", lambda ctx: {"median_translation_cm": 9.0})
    got = ablation.run_one(str(ws.root), cfg, "base", 0)
    assert not trained and got["eval"]["median_translation_cm"] == 2.49
    assert json.loads(done.read_text())["key"] == run_key(ws, run_cfg) != old["key"]
    done.write_text(json.dumps({**old, "key": "some-other-key"}))
    got = ablation.run_one(str(ws.root), cfg, "base", 0)
    assert len(trained) == 1 and got["eval"]["median_translation_cm"] == 9.0


def test_comparable_drops_only_what_differs_between_two_runs_of_the_same_settings():
    """What the Ray test and benchmark compare between engines: figures stay, timings and keys go."""
    run = {"mode": "poi", "seed": 0, "key": "k-of-workspace-a",
           "train": {"seconds": 212.4, "poi_fraction": 0.114, "poi_kept": 1234},
           "eval": {"mean_seconds": 0.8, "median_translation_cm": 2.39, "median_rotation_deg": 0.81}}
    data = {"runs": {"poi_s0": run}, "table": {"poi": {"t_cm_mean": 2.39, "train_s_mean": 212.4}}}
    other = {"runs": {"poi_s0": {**run, "key": "k-of-workspace-b", "train": {**run["train"], "seconds": 98.0},
                                 "eval": {**run["eval"], "mean_seconds": 0.3}}},
             "table": {"poi": {"t_cm_mean": 2.39, "train_s_mean": 98.0}}}
    assert comparable(data) == comparable(other)
    assert data["runs"]["poi_s0"]["key"] == "k-of-workspace-a"  # the input is left as it was
    kept = comparable(data)["runs"]["poi_s0"]
    assert kept["train"] == {"poi_fraction": 0.114, "poi_kept": 1234}
    assert kept["eval"] == {"median_translation_cm": 2.39, "median_rotation_deg": 0.81}
    changed = {**other, "runs": {"poi_s0": {**other["runs"]["poi_s0"],
                                            "eval": {**run["eval"], "median_translation_cm": 2.40}}}}
    assert comparable(changed) != comparable(data)  # a figure that differs is seen


def test_a_thread_share_reaches_the_training_but_not_the_run_key(tmp_path, monkeypatch):
    """``ablation --threads N`` (two ablations side by side on one machine): the runs train with N
    torch threads, their results are stored under the key of the same settings without a share, so a
    stored run stays current whatever share the next ablation uses, and a Ray task asks for N CPUs."""
    from pipeline.runner import ablation

    ws = stage_workspace(tmp_path)
    cfg = {"scr": {"iterations": 10, "threads": 2}, "evaluate": {"ransac": "poselib"}}
    trained = []  # stand-ins recording the training's settings (what this test asserts); the real
    # training and evaluation of ablation runs are exercised in test_engine_ray.py
    monkeypatch.setattr(ablation.train_stage, "job", lambda ctx: trained.append(ctx.config) or {"seconds": 2.0})
    monkeypatch.setattr(ablation.evaluate_stage, "job", lambda ctx: {"median_translation_cm": 3.0})
    got = ablation.run_one(str(ws.root), cfg, "poa", 0, threads=1)
    assert [c["scr"]["threads"] for c in trained] == [1]
    assert trained[0]["scr"]["mode"] == "poa" and trained[0]["scr"]["iterations"] == 10
    assert got["key"] == run_key(ws, _run_config(cfg, "poa", 0, None))
    for share in (None, 1, 3):  # stored under the unshared key: current for any share
        assert ablation.run_one(str(ws.root), cfg, "poa", 0, threads=share)["eval"]["median_translation_cm"] == 3.0
    assert len(trained) == 1
    tasks = ablation.ablation_tasks(ws, cfg, ["base", "poi"], [0], threads=1)
    assert [t.cpus for t in tasks] == [1.0, 1.0, 1.0]
    assert [t.cpus for t in ablation.ablation_tasks(ws, cfg, ["base"], [0])] == [2.0, 2.0]
    assert [t.name for t in tasks] == ["upstream", "base_s0", "poi_s0"]  # no hold: no fork, base first
    held = {**cfg, "scr": {**cfg["scr"], "hold_novel_until_gate": True}}
    tasks = {t.name: t for t in ablation.ablation_tasks(ws, held, ["base", "poi", "por"], [0, 1])}
    assert list(tasks) == ["upstream", "poi_s0", "base_s0", "por_s0", "poi_s1", "base_s1", "por_s1"]
    assert tasks["base_s1"].needs == ("upstream", "poi_s1") and tasks["poi_s1"].args[5] is True  # poi forks base
    assert not any(tasks[n].args[5] for n in ("base_s0", "por_s0"))
    assert [t.args[5] for t in ablation.ablation_tasks(ws, held, ["poi", "por"], [0])[1:]] == [False, False]
    # por alone needs poi's kept count of its seed: poi comes with it (stored: reused), without forking base
    alone = {t.name: t for t in ablation.ablation_tasks(ws, held, ["base", "por"], [1])}
    assert list(alone) == ["upstream", "base_s1", "poi_s1", "por_s1"]
    assert alone["por_s1"].needs == ("upstream", "poi_s1") and alone["base_s1"].needs == ("upstream",)
    assert not alone["poi_s1"].args[5]


def test_a_thread_share_below_one_is_refused_before_anything_runs(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    for bad in ("0", "-2", "two"):
        proc = subprocess.run([sys.executable, str(root / "pipeline" / "run.py"), "ablation", "-w", str(tmp_path / "ws"),
                               "--threads", bad], cwd=root, capture_output=True, text=True, timeout=120)
        assert proc.returncode == 2 and "--threads" in proc.stderr and "at least 1" in proc.stderr, proc.stderr
        assert not (tmp_path / "ws").exists()


def test_an_ablation_of_more_seeds_tables_the_stored_runs_of_the_same_settings(tmp_path, monkeypatch):
    """``ablation --seeds 1`` after ``--seeds 0``: ablation.json and the table hold both seeds; runs
    stored for other settings stay out of the table."""
    from pipeline.runner import ablation

    ws = stage_workspace(tmp_path)
    cfg = {"scr": {"iterations": 10}, "evaluate": {"ransac": "poselib"}}
    # stand-ins for the stages (the real ablation runs end to end in test_engine_ray.py); what this
    # test asserts is which results the table holds
    monkeypatch.setattr(ablation, "run_upstream", lambda *a, **k: None)
    monkeypatch.setattr(ablation.train_stage, "job", lambda ctx: {"seconds": 1.0})
    monkeypatch.setattr(ablation.evaluate_stage, "job", lambda ctx: {
        "median_translation_cm": 2.0 + ctx.config["scr"]["seed"], "median_rotation_deg": 1.0, "recall_5cm_5deg": 1.0})
    ablation.run_ablation(ws.root, cfg, modes=("base",), seeds=(0,))
    ablation.run_ablation(ws.root, cfg, modes=("base",), seeds=(1,))
    data = json.loads((ws.root / "ablation" / "ablation.json").read_text())
    assert sorted(data["runs"]) == ["base_s0", "base_s1"]
    assert data["table"]["base"]["seeds"] == 2 and data["table"]["base"]["t_cm_mean"] == 2.5
    other = {**cfg, "scr": {"iterations": 20}}
    ablation.run_ablation(ws.root, other, modes=("base",), seeds=(1,))  # another setting: a new table
    data = json.loads((ws.root / "ablation" / "ablation.json").read_text())
    assert sorted(data["runs"]) == ["base_s1"] and data["table"]["base"]["seeds"] == 1
