"""The training and evaluation code in parts: the old names still import from export.train and
export.evaluate, the parts import their siblings directly, and no import circle runs through
them (function-local imports counted)."""

import ast
import importlib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

TRAIN_NAMES = (
    "ARCH_DEFAULTS", "AUGMENTS", "CHECKPOINT", "COVARIANCE_KINDS", "FEATURE_NAMES",
    "LIMIT_MARGIN_DEG", "MIN_SEQUENCES", "MODEL_KINDS", "PREDICT_BATCH", "ROTATION_SHIFTS",
    "RUN_FILE", "RUN_FILES", "VALIDATION", "FeatureMaker", "Sequences", "TrainConfig",
    "Trained", "TrainingInterrupted", "augment_refusal", "build_net", "check_run_dir",
    "contiguous_validation", "fit_network", "labelled_sequences", "load_run",
    "raw_input_dict", "recording_shape", "rotated_training_sequences", "save_run",
    "seed_everything", "split_part", "train_model", "training_settings", "valid_targets",
)
EVALUATE_NAMES = (
    "CROSS", "MISSING", "PARTIAL", "REPORT_FILES", "EvaluationIncomplete", "_bundled",
    "build_tasks", "check_report_dir", "cross_session", "evaluate", "intra_blocks",
    "intra_fold", "intra_subject", "leave_one_subject_out", "metrics",
)
PACKAGES = ("export/train", "export/evaluation")


@pytest.mark.parametrize(("module", "names"), [("export.train", TRAIN_NAMES),
                                               ("export.evaluate", EVALUATE_NAMES)])
def test_every_old_name_still_imports_from_the_old_place(module, names):
    mod = importlib.import_module(module)
    missing = [n for n in names if not hasattr(mod, n)]
    assert not missing, f"{module} lost {missing}"


def test_a_name_has_one_definition_behind_the_facade():
    import export.evaluate
    import export.kinds
    import export.train
    from export.evaluation import protocols
    from export.train import config, model, runs

    assert export.train.TrainConfig is config.TrainConfig
    assert export.train.train_model is model.train_model
    assert export.train.save_run is runs.save_run
    assert export.train.MODEL_KINDS is export.kinds.MODEL_KINDS
    assert export.evaluate.intra_fold is protocols.intra_fold
    assert export.evaluate._bundled is protocols.bundled


def _modules():
    """``{dotted name: path}`` of every module of edge and export."""
    out = {}
    for pkg in ("edge", "export"):
        for path in (ROOT / pkg).rglob("*.py"):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


def _imports(name, path, modules):
    """The project modules ``name`` imports anywhere in its file (local imports too)."""
    package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package[: len(package) - node.level + 1] + [base]).strip(".")
            subs = [f"{base}.{a.name}" for a in node.names]
            found.update(s for s in subs if s in modules)
            if not all(s in modules for s in subs):
                found.add(base)
    return {m for m in found if m in modules and m != name}


def test_the_parts_import_their_siblings_not_their_package():
    modules = _modules()
    for pkg in PACKAGES:
        package = pkg.replace("/", ".")
        for path in (ROOT / pkg).glob("*.py"):
            if path.name == "__init__.py":
                continue
            name = f"{package}.{path.stem}"
            assert package not in _imports(name, path, modules), (
                f"{name} imports its package's __init__; import the sibling module directly")


def test_the_parts_have_a_module_docstring():
    for pkg in PACKAGES:
        for path in (ROOT / pkg).glob("*.py"):
            assert ast.get_docstring(ast.parse(path.read_text())), f"{path} has no docstring"


# export.evaluate and its protocols still meet export.backends in a circle: the task runner
# (export/backends/tasks.py) imports the protocols it runs.  Every other module here is in none.
NO_CIRCLE = ("export.metrics", "export.predict", "export.train", "export.train.config",
             "export.train.sequences", "export.train.loop", "export.train.model",
             "export.train.runs", "export.evaluation.report", "export.session", "export.demo",
             "export.bundle_writer", "export.nets", "export.kinds", "export.synth",
             "export.recordings", "export.emg2pose")


def test_no_import_circle_runs_through_the_training_predict_or_the_metrics():
    modules = _modules()
    graph = {m: _imports(m, p, modules) for m, p in modules.items()}
    for start in NO_CIRCLE:
        seen, todo = set(), list(graph[start])
        while todo:
            m = todo.pop()
            assert m != start, f"{start} imports itself through {sorted(seen)}"
            if m not in seen:
                seen.add(m)
                todo.extend(graph[m])
