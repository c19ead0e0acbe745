"""Checkpoint loading never executes pickled code: hostile files are refused with a clear error, and their payload
(which would create a sentinel file) never runs.

Every payload is live: a positive control loads the same files with plain ``torch.load(weights_only=False)`` in a
subprocess and sees each sentinel appear. ``load_checkpoint`` must refuse all of them with a
:class:`CheckpointError` saying it refuses to unpickle the file and naming the callable, with no sentinel created.
"""
from __future__ import annotations

import argparse
import builtins
import io
import os
import pickle
import subprocess
import sys
import time
import types
import zipfile
from pathlib import Path

import pytest
import torch

from levstereo_core.backbones.checkpoint import CheckpointError, load_checkpoint

pytestmark = pytest.mark.filterwarnings("ignore:Detected pickle protocol:UserWarning")


class Payload:
    """Pickles as the call ``func(*args)``: what a hostile checkpoint contains."""

    def __init__(self, func, *args):
        self.func, self.args = func, args

    def __reduce__(self):
        return self.func, self.args


def state():
    return {"stereo_matching_net.feature_extractor.resnet_feature_network.conv1.0.weight": torch.ones(2, 2, 3, 3)}


def torch_bytes(obj, *, legacy=False) -> bytes:
    buf = io.BytesIO()
    torch.save(obj, buf, _use_new_zipfile_serialization=not legacy)
    return buf.getvalue()


def with_data_pkl(raw: bytes, pickle_bytes: bytes) -> bytes:
    """A genuine torch zip archive whose data.pkl is replaced (same layout, version and byte-order records)."""
    src, out = zipfile.ZipFile(io.BytesIO(raw)), io.BytesIO()
    with zipfile.ZipFile(out, "w", zipfile.ZIP_STORED) as dst:
        for info in src.infolist():
            dst.writestr(info, pickle_bytes if info.filename.endswith("data.pkl") else src.read(info.filename))
    return out.getvalue()


def getattr_chain(command: str) -> bytes:
    """A hand-written protocol-0 pickle: ``getattr(__import__('os'), 'system')(command)`` — no class named in it
    is a callable that does harm by itself."""
    return (b"cbuiltins\ngetattr\n(cbuiltins\n__import__\n(V" + b"os" + b"\ntRV" + b"system" + b"\ntR(V"
            + command.encode() + b"\ntR.")


class FakeCfgNode(dict):
    """Stands for yacs' CfgNode (registered as yacs.config.CfgNode while pickling)."""


def payloads(tmp: Path) -> dict[str, tuple[bytes, Path, str]]:
    """name -> (file bytes, its sentinel, a word the refusal must contain)."""
    out = {}

    def sentinel(name):
        return tmp / f"pwned_{name}"

    def touch(name):
        return f"touch {sentinel(name)}"

    def write(name):
        return f"open({str(sentinel(name))!r}, 'w').write('x')"

    out["os.system"] = (torch_bytes({"epoch": 1, "model": state(), "args": Payload(os.system, touch("os.system"))}),
                        sentinel("os.system"), "system")
    out["builtins.exec"] = (torch_bytes({"model": state(), "cfg": Payload(builtins.exec, write("builtins.exec"))}),
                            sentinel("builtins.exec"), "exec")
    out["builtins.eval"] = (torch_bytes({"model": state(), "epoch": Payload(eval, write("builtins.eval"))}),
                            sentinel("builtins.eval"), "eval")
    out["subprocess.Popen"] = (torch_bytes({"model": state(), "args": Payload(
        subprocess.Popen, ["touch", str(sentinel("subprocess.Popen"))])}), sentinel("subprocess.Popen"), "Popen")
    out["subprocess.check_output"] = (torch_bytes({"model": state(), "optimizer": Payload(
        subprocess.check_output, ["touch", str(sentinel("subprocess.check_output"))])}),
        sentinel("subprocess.check_output"), "check_output")
    # __reduce__ deep inside the configuration: a yacs-like CfgNode > list > dict, and an argparse.Namespace
    yacs = types.ModuleType("yacs.config")
    FakeCfgNode.__module__, FakeCfgNode.__qualname__ = "yacs.config", "CfgNode"
    yacs.CfgNode = FakeCfgNode
    sys.modules.update({"yacs": types.ModuleType("yacs"), "yacs.config": yacs})
    try:
        cfg = FakeCfgNode(MODEL=FakeCfgNode(PARAMS=[{"max_disp": 192}, {"hook": Payload(os.system, touch("cfg"))}]))
        out["nested in cfg"] = (torch_bytes({"model": state(), "cfg": cfg}), sentinel("cfg"), "system")
    finally:
        del sys.modules["yacs"], sys.modules["yacs.config"]
    namespace = argparse.Namespace(lr=1e-3, extra={"deep": [Payload(builtins.exec, write("namespace"))]})
    out["nested in args"] = (torch_bytes({"model": state(), "args": namespace}), sentinel("namespace"), "exec")
    # the archive is genuine, only its data.pkl is hostile
    genuine = torch_bytes({"model": state()})
    out["zip with hostile data.pkl"] = (
        with_data_pkl(genuine, pickle.dumps(Payload(os.system, touch("data.pkl")), protocol=2)),
        sentinel("data.pkl"), "system")
    out["zip data.pkl, protocol 5"] = (
        with_data_pkl(genuine, pickle.dumps({"model": Payload(builtins.exec, write("p5"))}, protocol=5)),
        sentinel("p5"), "exec")
    out["zip data.pkl, getattr chain"] = (with_data_pkl(genuine, getattr_chain(touch("getattr"))),
                                          sentinel("getattr"), "getattr")
    out["legacy format"] = (torch_bytes({"model": state(), "args": Payload(os.system, touch("legacy"))}, legacy=True),
                            sentinel("legacy"), "system")
    out["bare pickle"] = (pickle.dumps(Payload(os.system, touch("bare")), protocol=2), sentinel("bare"), "system")
    out["bare pickle, protocol 4"] = (pickle.dumps(Payload(builtins.exec, write("p4")), protocol=4), sentinel("p4"),
                                      "exec")
    return out


@pytest.fixture(scope="module")
def hostile(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("hostile")
    files = {}
    for k, (name, (data, sentinel, word)) in enumerate(payloads(tmp).items()):
        path = tmp / f"hostile_{k}.pth"
        path.write_bytes(data)
        files[name] = (path, sentinel, word)
    return files


CONTROL = """
import sys, time, types, torch
yacs = types.ModuleType("yacs.config")  # unrestricted unpickling needs the class the cfg was pickled as
yacs.CfgNode = type("CfgNode", (dict,), {"__module__": "yacs.config"})
sys.modules.update({"yacs": types.ModuleType("yacs"), "yacs.config": yacs})
for path in sys.argv[1:]:
    try:
        torch.load(path, weights_only=False)
    except Exception:
        pass  # the payload ran (or not) before the rest of the file failed to make sense
time.sleep(0.5)  # let spawned `touch` processes finish
"""


def test_every_payload_is_live(tmp_path):
    """Positive control: unrestricted unpickling (in a subprocess) runs every payload (built the same way, with
    sentinels in another folder)."""
    control = payloads(tmp_path)
    paths = []
    for k, (data, _, _) in enumerate(control.values()):
        paths.append(tmp_path / f"control_{k}.pth")
        paths[-1].write_bytes(data)
    subprocess.run([sys.executable, "-c", CONTROL, *map(str, paths)], check=True, timeout=120, capture_output=True)
    missing = [name for name, (_, sentinel, _) in control.items() if not sentinel.exists()]
    assert not missing, f"payloads that did not run even with weights_only=False: {missing}"


NAMES = ["os.system", "builtins.exec", "builtins.eval", "subprocess.Popen", "subprocess.check_output", "nested in cfg",
         "nested in args", "zip with hostile data.pkl", "zip data.pkl, protocol 5", "zip data.pkl, getattr chain",
         "legacy format", "bare pickle", "bare pickle, protocol 4"]


@pytest.mark.parametrize("name", NAMES)
def test_hostile_checkpoint_is_refused_and_never_executed(hostile, name):
    assert sorted(hostile) == sorted(NAMES)
    path, sentinel, word = hostile[name]
    with pytest.raises(CheckpointError) as err:
        load_checkpoint(path)
    message = str(err.value)
    assert message.startswith(f"{path}: refusing to unpickle this checkpoint"), message
    assert word in message, message  # names the callable the file tried to run
    assert "weights_only` set to `False`" not in message and "add_safe_globals" not in message  # no unsafe advice
    time.sleep(0.2)  # a spawned process would have created the sentinel by now
    assert not sentinel.exists()
