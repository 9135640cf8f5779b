"""Evaluation as tasks: the same results in this process, a local pool and Ray; the task
store (resume after a killed run, corrupt entries, failed tasks); the backends' flag and
connection errors; the emg2pose user selection and session composition."""

import shutil
import signal
import subprocess
import sys
import time
import types

import numpy as np
import psutil
import pytest
import torch
from testkit import user_error

from edge.errors import UserError
from edge.recordings import EMG2POSE_JOINT_NAMES, read_recording
from export.backends import (
    STORE_DIR,
    RecordingRef,
    Task,
    TaskResult,
    TaskStore,
    make_backend,
    run_tasks,
)
from export.backends.ray_backend import RayBackend
from export.cli import main as export_main
from export.evaluate import evaluate
from export.evaluation import protocols as evaluate_mod
from export.synth import write_synthetic
from export.train import TrainConfig, fit_network

SMALL = ["--protocol", "intra", "--folds", "2", "--epochs", "2", "--models", "trr,mlp-tdf"]
TOTAL = 2 * 2 * 3  # recordings x folds x (trr, mlp-tdf, mean)


def small(data, out, **kw):
    """The small evaluation through the Python API."""
    return evaluate(data, "intra", ["trr", "mlp-tdf"], out, folds=2,
                    cfg=TrainConfig(epochs=2), **kw)


def cli_args(data, out, *extra):
    return ["evaluate", "--data", str(data), *SMALL, "--out", str(out), *extra]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp("bk") / "data"
    write_synthetic(d, subjects=2, minutes=0.3, seed=3)
    return d


@pytest.fixture(scope="module")
def reference(data, tmp_path_factory):
    """The in-process run (workers 1): its report directory."""
    out = tmp_path_factory.mktemp("ref") / "rep"
    small(data, out, workers=1)
    return out


def spawned_workers():
    return [p for p in psutil.Process().children(recursive=True)
            if "spawn_main" in " ".join(p.cmdline())]


# --------------------------------------------------------------------------- same numbers


def test_local_pool_gives_the_in_process_results(data, reference, tmp_path, capsys):
    assert export_main(cli_args(data, tmp_path / "rep", "--workers", "2")) == 0
    out = capsys.readouterr().out
    assert f"{TOTAL} tasks: 0 already done (reused), {TOTAL} to run on local (2 workers)" in out
    assert (tmp_path / "rep" / "results.csv").read_bytes() == \
        (reference / "results.csv").read_bytes()
    assert len(list((tmp_path / "rep" / "tasks").glob("*.npz"))) == TOTAL


@pytest.fixture(scope="module")
def ray_instance():
    ray = pytest.importorskip("ray")
    handlers = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()
    for sig, handler in handlers.items():  # ray.init replaced them: later tests expect ours
        signal.signal(sig, handler)


def test_ray_gives_the_in_process_results(data, reference, ray_instance, tmp_path, capsys):
    lines = []
    small(data, tmp_path / "rep", backend="ray", progress=lines.append)
    assert lines[0].endswith("to run on ray (the Ray instance of this process, 2 CPUs)")
    assert len(lines) == 1 + TOTAL
    assert (tmp_path / "rep" / "results.csv").read_bytes() == \
        (reference / "results.csv").read_bytes()
    assert ray_instance.is_initialized()  # not ours to stop


# --------------------------------------------------------------------------- the store


def test_a_killed_run_resumes_with_only_the_missing_tasks(data, reference, tmp_path, capsys):
    out = tmp_path / "rep"
    cmd = [sys.executable, "-m", "export.cli", *cli_args(data, out, "--workers", "2")]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while not list((out / "tasks").glob("*.npz")) and proc.poll() is None:
        assert time.monotonic() < deadline, "no task finished in 120 s"
        time.sleep(0.01)
    workers = psutil.Process(proc.pid).children(recursive=True)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    stored = len(list((out / "tasks").glob("*.npz")))
    assert 1 <= stored < TOTAL, f"{stored} tasks stored: the run was not killed mid-way"
    # the orphaned pool workers notice and exit instead of finishing their tasks
    gone, alive = psutil.wait_procs(workers, timeout=10)
    assert not alive
    # the same evaluation again (here in this process: the keys do not depend on where)
    assert export_main(cli_args(data, out, "--workers", "1")) == 0
    rerun = capsys.readouterr().out
    assert f"{TOTAL} tasks: {stored} already done (reused), {TOTAL - stored} to run" in rerun
    ran = [line for line in rerun.splitlines() if line.startswith("[")]
    assert len(ran) == TOTAL - stored
    assert ran[0].startswith(f"[{stored + 1}/{TOTAL}]")
    assert (out / "results.csv").read_bytes() == (reference / "results.csv").read_bytes()
    assert not list((out / "tasks").glob(".*.tmp"))


def test_corrupt_store_entries_are_computed_again(data, reference, tmp_path, caplog):
    out = tmp_path / "rep"
    shutil.copytree(reference / "tasks", out / "tasks")
    entries = sorted((out / "tasks").glob("*.npz"))
    truncated, garbage, swapped = entries[:3]
    truncated.write_bytes(truncated.read_bytes()[:200])
    garbage.write_bytes(b"not a task")
    shutil.copy(entries[3], swapped)  # a whole entry, but of another task
    lines = []
    small(data, out, workers=1, progress=lines.append)
    assert lines[0].startswith(f"{TOTAL} tasks: {TOTAL - 3} already done (reused), 3 to run")
    warned = [r.getMessage() for r in caplog.records if "cannot be used" in r.getMessage()]
    assert len(warned) == 3 and any("holds another task" in w for w in warned)
    assert (out / "results.csv").read_bytes() == (reference / "results.csv").read_bytes()


def test_a_changed_or_missing_data_file_fails_the_task_not_the_run(tmp_path):
    write_synthetic(tmp_path, subjects=1, minutes=0.1, seed=1)
    path = tmp_path / "Subject_01.fif"
    ref = RecordingRef.of("Subject_01", [path])
    assert ref.load().n_times == 3000
    with open(path, "ab") as f:
        f.write(b"\0")
    with pytest.raises(UserError, match="sha256 differs.*same data"):
        ref.load()
    path.unlink()
    with pytest.raises(UserError, match="does not exist here.*same path on every node"):
        ref.load()


# --------------------------------------------------------------------------- failures


def test_nan_train_loss_is_an_error():
    x = np.full((40, 10, 3), np.nan, np.float32)
    y = np.zeros((40, 2))
    net = torch.nn.Sequential(torch.nn.Flatten(), torch.nn.Linear(30, 2))
    with pytest.raises(UserError, match="train loss of epoch 1 is nan.*lower learning rate"):
        fit_network(net, x, y, x[:4], y[:4], TrainConfig(epochs=3), 16)


def diverge_on(monkeypatch, subject, kind, fold):
    """Make the training of one (subject, kind, fold) diverge: NaN loss in fit_network."""
    real = evaluate_mod.train_model

    def train_model(k, parts, cfg, **kw):
        if k == kind and kw.get("groups", [None])[0] == subject and cfg.seed == fold - 1:
            with monkeypatch.context() as m:
                m.setattr(torch.nn.HuberLoss, "forward",
                          lambda self, a, b: (a - b).abs().sum() * float("nan"))
                return real(k, parts, cfg, **kw)
        return real(k, parts, cfg, **kw)

    monkeypatch.setattr(evaluate_mod, "train_model", train_model)


def test_a_failed_task_is_missing_in_the_report_and_rerun_alone(data, reference, tmp_path,
                                                                 capsys, monkeypatch):
    out = tmp_path / "rep"
    diverge_on(monkeypatch, "Subject_02", "trr", fold=1)
    args = cli_args(data, out, "--workers", "1")  # in this process: the patch applies
    assert export_main(args) == 1
    captured = capsys.readouterr()
    failed = [line for line in captured.out.splitlines() if "FAILED" in line]
    assert len(failed) == 1
    assert "intra Subject_02 fold 1 trr (task " in failed[0] and "training diverged" in failed[0]
    key = failed[0].split("(task ")[1].split(")")[0]
    assert (out / "tasks" / f"{key}.failed.json").is_file()
    assert not (out / "tasks" / f"{key}.npz").exists()
    errors = [line for line in captured.err.splitlines() if "error:" in line]
    assert len(errors) == 1 and "Traceback" not in captured.err
    assert f"1 of {TOTAL} task(s) failed (intra Subject_02 fold 1 trr" in errors[0]
    assert "--force" in errors[0]
    rows = {tuple(r.split(",")[1:4]): r.split(",")[4:] for r in
            (out / "results.csv").read_text().splitlines()[1:]}
    assert set(rows[("trr", "Subject_02", "mae")]) == {"missing"}
    assert float(rows[("trr", "Subject_01", "mae")][0]) > 0
    assert float(rows[("mlp-tdf", "Subject_02", "mae")][0]) > 0  # its other models are kept
    report = (out / "report.md").read_text()
    assert "| Subject_02 | trr | missing (1 of 2 folds failed) | missing |" in report
    ref_rows = {tuple(r.split(",")[1:4]): r.split(",")[4] for r in
                (reference / "results.csv").read_text().splitlines()[1:]}
    # trr's mean is over Subject_01 alone, and says so
    assert f"| trr | {float(ref_rows[('trr', 'Subject_01', 'mae')]):.2f} ± 0.00 |" in report
    assert "| 1 of 2 |" in report and "| mean |" in report
    assert "(1 of 2 subjects)" in captured.out
    monkeypatch.undo()
    assert export_main([*args, "--force"]) == 0
    rerun = capsys.readouterr().out
    assert f"{TOTAL} tasks: {TOTAL - 1} already done (reused), 1 to run" in rerun
    assert [line.split(": ")[0] for line in rerun.splitlines() if line.startswith("[")] == \
        [f"[{TOTAL}/{TOTAL}] intra Subject_02 fold 1 trr"]
    assert not (out / "tasks" / f"{key}.failed.json").exists()
    assert (out / "results.csv").read_bytes() == (reference / "results.csv").read_bytes()


def test_ctrl_c_stops_the_pool_workers(data, tmp_path):
    def interrupt(line):
        if line.startswith("["):
            raise KeyboardInterrupt

    t0 = time.monotonic()
    with pytest.raises(KeyboardInterrupt, match=f"1 of {TOTAL} task.s. finished and stored"):
        small(data, tmp_path / "rep", workers=2, progress=interrupt)
    assert time.monotonic() - t0 < 60
    assert not spawned_workers()
    assert (tmp_path / "rep" / "partial_results.csv").is_file()


# --------------------------------------------------------------------------- flags, Ray


def test_backend_flag_errors(data, tmp_path, capsys):
    out = str(tmp_path / "rep")
    user_error(export_main, capsys, cli_args(data, out, "--address", "auto"), "--address",
               "--backend ray")
    user_error(export_main, capsys, cli_args(data, out, "--backend", "ray", "--address", "auto",
                                             "--workers", "2"), "--workers", "leave out")
    user_error(export_main, capsys, ["evaluate", "--data", str(data), "--protocol", "intra",
                                     "--models", "trr,nope", "--out", out],
               "unknown model(s) nope", "trr-simplified", "mlp-tdf")
    assert not (tmp_path / "rep").exists()


def test_ray_missing_is_a_user_error(data, tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    user_error(export_main, capsys, cli_args(data, tmp_path / "rep", "--backend", "ray"),
               "the ray backend needs Ray", "pip install 'trr-edge[cluster]'")
    assert not (tmp_path / "rep").exists()


@pytest.mark.parametrize("address,words", [
    ("127.0.0.1:1", ["no Ray cluster answers there", "ray start --head"]),
    ("headnode", ["is not a Ray address", "HOST:PORT"]),
])
def test_a_bad_address_is_a_user_error_before_the_work(data, tmp_path, capsys, address,
                                                       words):
    pytest.importorskip("ray")
    t0 = time.monotonic()
    user_error(export_main, capsys, cli_args(data, tmp_path / "rep", "--backend", "ray",
                                             "--address", address), *words)
    assert time.monotonic() - t0 < 10
    assert not (tmp_path / "rep").exists()


class FakeRay(types.SimpleNamespace):
    """What RayBackend calls of ray: init, is_initialized, cluster_resources, shutdown."""

    def __init__(self, fail=None):
        super().__init__(inits=[], shutdowns=0, up=False, fail=fail)

    def is_initialized(self):
        return self.up

    def init(self, **kw):
        if self.fail:
            raise self.fail
        self.inits.append(kw)
        self.up = True
        signal.signal(signal.SIGTERM, lambda *_: None)  # as ray.init does in this process

    def cluster_resources(self):
        return {"CPU": 2.0}

    def shutdown(self):
        self.shutdowns += 1
        self.up = False


def test_ray_starts_and_stops_a_local_instance_and_leaves_a_cluster_running(monkeypatch):
    import export.backends.ray_backend as rb

    fake = FakeRay()
    monkeypatch.setattr(rb, "import_ray", lambda: fake)
    before = signal.getsignal(signal.SIGTERM)
    with make_backend("ray", workers=2) as b:
        assert fake.inits == [{"num_cpus": 2, "include_dashboard": False,
                               "log_to_driver": False}]
        assert b.where(5) == "ray (local instance, 2 CPUs)"
    assert fake.shutdowns == 1
    assert signal.getsignal(signal.SIGTERM) is before  # ray's handler does not outlive the run
    with RayBackend(address="auto") as b:
        assert fake.inits[-1] == {"address": "auto", "log_to_driver": False}
        assert b.where(5) == "ray (cluster auto, 2 CPUs)"
    assert fake.shutdowns == 1  # a cluster we joined is not ours to stop
    fake = FakeRay(fail=ConnectionError("Could not find any running Ray instance."))
    monkeypatch.setattr(rb, "import_ray", lambda: fake)
    with pytest.raises(UserError, match="cannot join the Ray cluster.*ray start --head"):
        RayBackend(address="auto").__enter__()


# --------------------------------------------------------------------------- emg2pose


# --------------------------------------------------------------------------- the handed work


def _fold_work(task):
    """A work function of the runner's tests: the fold number as the prediction."""
    if task.fold == 3:
        raise UserError("fold 3 cannot be run")
    return TaskResult(np.zeros((4, 2)), {task.kind: np.full((4, 2), float(task.fold))}, 0.0)


def test_the_runner_runs_the_work_it_is_handed_and_stores_it(tmp_path):
    ref = RecordingRef("r", (), ())
    tasks = [Task("intra", "trr", (ref,), 0, k, 3, {}) for k in (1, 2, 3)]
    store = TaskStore(tmp_path / STORE_DIR)
    run = run_tasks(_fold_work, tasks, store, make_backend("local", 1))
    assert (run.ran, run.reused) == (3, 0)
    assert [float(run.results[t.key].preds["trr"][0, 0]) for t in tasks[:2]] == [1.0, 2.0]
    assert run.failures[tasks[2].key].error == "fold 3 cannot be run"
    again = run_tasks(_fold_work, tasks[:2], store, make_backend("local", 1))
    assert (again.ran, again.reused) == (0, 2)  # stored under the same keys


def test_the_task_runner_imports_no_domain_module():
    import ast
    from pathlib import Path

    import export.backends as backends

    domain = {"export.evaluate", "export.train", "export.predict"}
    for path in Path(backends.__file__).parent.glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                names = {node.module} | {f"{node.module}.{a.name}" for a in node.names}
            elif isinstance(node, ast.Import):
                names = {a.name for a in node.names}
            else:
                continue
            assert not names & domain, f"{path.name} imports {names & domain}"


@pytest.fixture(scope="module")
def e2p(tmp_path_factory):
    """Three users, written in no particular order; user u1 has a big and a small session,
    u2 two sessions of the same size (the tie goes to s1)."""
    pytest.importorskip("h5py")
    from export.emg2pose import synthetic_emg2pose_arrays, write_emg2pose

    d = tmp_path_factory.mktemp("e2p")
    layout = [  # file, user, session, stage, side, seconds, seed, IK-failure spans
        ("u2_s2.hdf5", "u2", "s2", "a", "left", 8.0, 5, ()),
        ("u1_b.hdf5", "u1", "big", "stage_b", "right", 8.0, 1, ()),
        ("u1_a.hdf5", "u1", "big", "stage_a", "right", 6.0, 2, ((2000, 2050),)),
        ("u1_small.hdf5", "u1", "small", "stage_a", "right", 4.0, 3, ()),
        ("u3.hdf5", "u3", "s1", "a", "right", 4.0, 6, ()),
        ("u2_s1.hdf5", "u2", "s1", "a", "right", 8.0, 4, ()),
    ]
    for name, user, session, stage, side, seconds, seed, ik in layout:
        emg, ang = synthetic_emg2pose_arrays(seed, seconds, 500.0, ik)
        write_emg2pose(d / name, emg, ang, 500.0, user, session, stage, side)
    return d


def test_users_are_selected_in_order_one_large_session_each(e2p):
    from export.emg2pose import index_files, select_sessions

    chosen = select_sessions(index_files(sorted(e2p.iterdir())), 2)
    assert [(u, s, [p.name for p in f]) for u, s, f in chosen] == [
        ("u1", "big", ["u1_a.hdf5", "u1_b.hdf5"]),  # stage_a before stage_b
        ("u2", "s1", ["u2_s1.hdf5"]),  # the tie with s2 goes to the first in sorted order
    ]
    with pytest.raises(UserError, match="has 3 emg2pose user.*--users 3 or fewer"):
        select_sessions(index_files(sorted(e2p.iterdir())), 4)


def test_a_session_is_composed_first_halves_then_second_halves(e2p):
    from export.emg2pose import compose_session

    a, b = read_recording(e2p / "u1_a.hdf5"), read_recording(e2p / "u1_b.hdf5")
    ha, hb = a.n_times // 2, b.n_times // 2
    rec = compose_session([e2p / "u1_a.hdf5", e2p / "u1_b.hdf5"], context=100)
    pieces = [a.emg[:, :ha], b.emg[:, :hb], a.emg[:, ha:], b.emg[:, hb:]]
    np.testing.assert_array_equal(rec.emg, np.concatenate(pieces, axis=1))
    np.testing.assert_array_equal(rec.angles, np.concatenate(
        [a.angles[:, :ha], b.angles[:, :hb], a.angles[:, ha:], b.angles[:, hb:]], axis=1))
    assert rec.name == "u1" and rec.meta["session"] == "big" and rec.emg.shape[0] == 16
    joins = [ha, ha + hb, ha + hb + (a.n_times - ha)]
    spans = [(round(o * rec.fs), round((o + d) * rec.fs)) for o, d, desc in rec.annotations
             if desc == "BAD_join"]
    assert spans == [(j, j + 100) for j in joins]
    # u1_a's IK failure at its samples 2000-2049 (second half) moved with its samples
    expected = np.zeros(rec.n_times, bool)
    expected[ha + hb + (2000 - ha):ha + hb + (2050 - ha)] = True
    for j in joins:
        expected[j:j + 100] = True
    np.testing.assert_array_equal(rec.bad_mask(), expected)


def test_intra_over_two_emg2pose_users(e2p, tmp_path):
    out = tmp_path / "rep"
    summary = evaluate(e2p, "intra", ["trr"], out, folds=2, users=2,
                       cfg=TrainConfig(epochs=1), workers=1)
    assert summary["trr"]["subjects"] == (2, 2)
    lines = (out / "results.csv").read_text().splitlines()
    assert lines[0].split(",")[5:] == list(EMG2POSE_JOINT_NAMES)
    assert {r.split(",")[2] for r in lines[1:]} == {"u1", "u2"}
    assert all(len(r.split(",")) == 5 + 20 for r in lines)
    report = (out / "report.md").read_text()
    table = report.split("## Per joint")[1].split("## Per subject")[0]
    names = [line.split(" | ")[0][2:] for line in table.splitlines()[4:] if line]
    assert names == list(EMG2POSE_JOINT_NAMES)


def test_users_flag_errors(e2p, data, tmp_path, capsys):
    out = str(tmp_path / "rep")
    base = ["evaluate", "--protocol", "intra", "--out", out]
    user_error(export_main, capsys, [*base, "--data", str(data), "--users", "1"],
               "--users", "--subjects")
    user_error(export_main, capsys, [*base, "--data", str(e2p), "--users", "5"],
               "has 3 emg2pose user(s)", "--users 3")
    user_error(export_main, capsys, [*base, "--data", str(e2p), "--users", "1", "--subjects",
                                     "u1_a"], "give one")


def test_recordings_of_two_joint_sets_are_refused_before_the_work(e2p, data, tmp_path):
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    shutil.copy(data / "Subject_01.fif", mixed)
    shutil.copy(e2p / "u3.hdf5", mixed)
    with pytest.raises(UserError, match="differ in their joints.*one set-up"):
        evaluate(mixed, "intra", ["mlp-tdf"], tmp_path / "rep", folds=2, workers=1)
    assert not (tmp_path / "rep").exists()


def test_models_help_lists_every_model_kind_without_importing_torch_to_parse(capsys,
                                                                             monkeypatch):
    from export.train import MODEL_KINDS

    monkeypatch.setenv("COLUMNS", "1000")  # no line breaks inside a hyphenated kind
    with pytest.raises(SystemExit):
        export_main(["evaluate", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert f"comma-separated, of {', '.join(MODEL_KINDS)}" in text
    code = ("import sys; from export.cli import build_parser; build_parser(); "
            "print('export.train' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.stdout.strip() == "False", r.stderr
