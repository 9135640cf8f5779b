"""`deploy_bundle` and `trr-edge deploy`: a new verified directory, then one rename of `current`."""

import os
import shutil
import threading
from pathlib import Path

import pytest

import edge.bundle.deploy as deploy_mod
from edge.bundle import BundleError, load_bundle
from edge.bundle.deploy import deploy_bundle
from edge.cli import main as edge_main
from edge.errors import UserError


@pytest.fixture
def bundle(tiny_bundle):
    return tiny_bundle / "bundle"


def leftovers(dev):
    """Temporary files or directories a deploy may have left behind."""
    names = [p.name for p in (dev / "bundles").iterdir()] if (dev / "bundles").exists() else []
    return [n for n in names if n.startswith(".")] + \
        [p.name for p in dev.iterdir() if p.name.startswith("current.")]


def corrupt(src, dst):
    shutil.copytree(src, dst)
    p = dst / "pipeline.json"
    p.write_bytes(p.read_bytes().replace(b"1", b"2", 1))  # the manifest's hash is now wrong
    return dst


def test_first_and_second_deploy_switch_current_and_keep_the_old(bundle, tmp_path):
    dev = tmp_path / "dev"
    one = deploy_bundle(bundle, dev, name="v1")
    assert one.bundle_dir == dev / "bundles" / "v1" and one.previous is None
    assert os.readlink(dev / "current") == "bundles/v1"  # relative: the tree can be moved
    assert load_bundle(dev / "current").model_path == (dev / "bundles/v1/model.onnx").resolve()
    two = deploy_bundle(bundle, dev, name="v2")
    assert os.readlink(dev / "current") == "bundles/v2" and two.previous == "bundles/v1"
    assert load_bundle(dev / "bundles" / "v1")  # kept, intact
    assert sorted(p.name for p in (dev / "bundles").iterdir()) == ["v1", "v2"]
    assert leftovers(dev) == []
    assert oct((dev / "bundles/v2/model.onnx").stat().st_mode & 0o777) == "0o644"


def test_default_name_is_the_bundle_name_and_utc_time(bundle, tmp_path):
    got = deploy_bundle(bundle, tmp_path / "dev", now=0)
    assert got.bundle_dir.name == "bundle-19700101T000000Z"
    # the same second again: refused rather than replaced
    with pytest.raises(UserError, match="already exists; a deployed bundle is never replaced"):
        deploy_bundle(bundle, tmp_path / "dev", now=0)


def test_current_switches_atomically_for_a_reader(bundle, tmp_path):
    """A reader resolving `current` in a loop while it is switched 12 times never misses it."""
    dev = tmp_path / "dev"
    deploy_bundle(bundle, dev, name="v0")
    misses, seen, stop = [], set(), threading.Event()

    def reader():
        while not stop.is_set():
            try:
                seen.add(os.readlink(dev / "current"))
                os.stat(dev / "current" / "manifest.json")
            except OSError as exc:
                misses.append(exc)

    t = threading.Thread(target=reader)
    t.start()
    try:
        for i in range(1, 13):
            deploy_bundle(bundle, dev, name=f"v{i}")
    finally:
        stop.set()
        t.join(5)
    assert misses == []
    assert len(seen) > 1 and os.readlink(dev / "current") == "bundles/v12"


def test_current_resolves_after_every_file_system_step_of_a_deploy(bundle, tmp_path,
                                                                   monkeypatch):
    """Deterministic form of the above: after each unlink, symlink, rename or replace the
    deploy makes, `current` still resolves to a complete bundle (the old one, then the new)."""
    dev = tmp_path / "dev"
    deploy_bundle(bundle, dev, name="v1")
    states = []

    def watched(real):
        def call(*args, **kwargs):
            result = real(*args, **kwargs)
            states.append((real.__name__, os.path.exists(dev / "current" / "manifest.json"),
                           os.readlink(dev / "current") if os.path.islink(dev / "current")
                           else None))
            return result
        return call

    for fn in ("unlink", "symlink", "rename", "replace"):
        monkeypatch.setattr(os, fn, watched(getattr(os, fn)))
    deploy_bundle(bundle, dev, name="v2")
    monkeypatch.undo()
    assert [s[0] for s in states if s[0] in ("replace",)] == ["replace"]
    assert all(ok for _fn, ok, _link in states), states
    links = [link for _fn, _ok, link in states]
    assert set(links) == {"bundles/v1", "bundles/v2"} and links[-1] == "bundles/v2"


def test_refuses_to_overwrite_an_existing_bundle(bundle, tmp_path):
    dev = tmp_path / "dev"
    deploy_bundle(bundle, dev, name="v1")
    deploy_bundle(bundle, dev, name="v2")
    marker = dev / "bundles" / "v1" / "notes.txt"
    marker.write_text("mine")
    with pytest.raises(UserError, match=r"bundles/v1 already exists.*choose another --name"):
        deploy_bundle(bundle, dev, name="v1")
    assert marker.read_text() == "mine"
    assert os.readlink(dev / "current") == "bundles/v2"
    # an empty directory of that name too (a rename would silently replace it)
    (dev / "bundles" / "empty").mkdir()
    with pytest.raises(UserError, match="already exists"):
        deploy_bundle(bundle, dev, name="empty")
    assert leftovers(dev) == []


def test_refuses_a_bad_bundle_and_writes_nothing(bundle, tmp_path):
    dev = tmp_path / "dev"
    deploy_bundle(bundle, dev, name="good")
    bad = corrupt(bundle, tmp_path / "bad")
    with pytest.raises(BundleError, match="does not match its sha256"):
        deploy_bundle(bad, dev, name="bad")
    assert sorted(p.name for p in (dev / "bundles").iterdir()) == ["good"]
    assert os.readlink(dev / "current") == "bundles/good"
    assert leftovers(dev) == []


def test_a_copy_that_fails_its_check_leaves_no_temporary_directory(bundle, tmp_path,
                                                                   monkeypatch):
    """The copy itself is verified: corrupted on the way (a bad disk, a full one)."""
    dev = tmp_path / "dev"
    deploy_bundle(bundle, dev, name="good")
    real_copy = deploy_mod._copy

    def damaging_copy(src, dst):
        real_copy(src, dst)
        (Path(dst) / "model.onnx").write_bytes(b"truncated")

    monkeypatch.setattr(deploy_mod, "_copy", damaging_copy)
    with pytest.raises(BundleError, match="model.onnx"):
        deploy_bundle(bundle, dev, name="next")
    assert sorted(p.name for p in (dev / "bundles").iterdir()) == ["good"]
    assert os.readlink(dev / "current") == "bundles/good" and leftovers(dev) == []

    def failing_copy(src, dst):
        real_copy(src, dst)
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(deploy_mod, "_copy", failing_copy)
    with pytest.raises(UserError, match="No space left on device; check the free space"):
        deploy_bundle(bundle, dev, name="next")
    assert leftovers(dev) == [] and not (dev / "bundles" / "next").exists()


def test_a_leftover_current_tmp_is_replaced_and_a_real_current_directory_refused(bundle,
                                                                                 tmp_path):
    dev = tmp_path / "dev"
    deploy_bundle(bundle, dev, name="v1")
    os.symlink("bundles/nowhere", dev / "current.tmp")  # an interrupted deploy's
    deploy_bundle(bundle, dev, name="v2")
    assert os.readlink(dev / "current") == "bundles/v2" and leftovers(dev) == []
    other = tmp_path / "other"
    shutil.copytree(bundle, other / "current")  # someone copied a bundle as 'current'
    with pytest.raises(UserError, match="is not a symbolic link"):
        deploy_bundle(bundle, other, name="v1")
    assert not (other / "bundles" / "v1").exists()


@pytest.mark.parametrize("name", ["", "..", "a/b", ".hidden"])
def test_bad_names_refused(bundle, tmp_path, name):
    with pytest.raises(UserError, match="cannot be a directory name"):
        deploy_bundle(bundle, tmp_path / "dev", name=name)


def test_a_symlinked_source_bundle_is_deployed_by_its_content(bundle, tmp_path):
    dev = tmp_path / "dev"
    deploy_bundle(bundle, dev, name="v1")
    got = deploy_bundle(dev / "current", tmp_path / "dev2", name="copy")  # a device's current
    assert not got.bundle_dir.is_symlink() and load_bundle(got.bundle_dir)


# ----------------------------------------------------------------------------- the CLI


def test_cli_deploy_prints_the_switch_and_the_reload_command(bundle, tmp_path, capsys):
    dev = tmp_path / "dev"
    assert edge_main(["deploy", "--bundle", str(bundle), "--to", str(dev), "--name", "v1"]) == 0
    out = capsys.readouterr().out
    assert f"{dev / 'current'} -> bundles/v1" in out
    assert "sudo systemctl reload trr-edge" in out


def test_cli_deploy_reload_without_systemctl_prints_the_command(bundle, tmp_path, capsys,
                                                                monkeypatch):
    monkeypatch.setattr(shutil, "which", lambda _name: None)
    assert edge_main(["deploy", "--bundle", str(bundle), "--to", str(tmp_path), "--name", "v1",
                      "--reload"]) == 0
    out = capsys.readouterr().out
    assert "systemctl is not available here: run 'systemctl reload trr-edge'" in out


def test_cli_deploy_reload_failure_is_one_line(bundle, tmp_path, capsys, monkeypatch):
    """systemctl present but the reload fails (no such unit, not root): rc 1, one line."""
    fake = tmp_path / "bin"
    fake.mkdir()
    (fake / "systemctl").write_text("#!/bin/sh\necho 'Failed to reload trr-edge.service: "
                                    "Unit trr-edge.service not loaded.' >&2\nexit 5\n")
    (fake / "systemctl").chmod(0o755)
    monkeypatch.setenv("PATH", f"{fake}:{os.environ['PATH']}")
    assert edge_main(["deploy", "--bundle", str(bundle), "--to", str(tmp_path / "dev"),
                      "--name", "v1", "--reload"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "the bundle is deployed but 'systemctl reload trr-edge' failed" \
        in err[0] and "Unit trr-edge.service not loaded" in err[0]
    assert os.readlink(tmp_path / "dev" / "current") == "bundles/v1"


def test_cli_deploy_bad_bundle_one_line_rc_1(bundle, tmp_path, capsys):
    bad = corrupt(bundle, tmp_path / "bad")
    assert edge_main(["deploy", "--bundle", str(bad), "--to", str(tmp_path / "dev")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("trr-edge: error: ") and "sha256" in err[0]
    assert not (tmp_path / "dev").exists()
