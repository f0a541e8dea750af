"""Host records in training checkpoints (dgh_avatar.host)."""
import json

import torch

from dgh_avatar import host
from dgh_avatar.host import host_info, record_host


def test_host_info_is_plain_and_describes_this_process():
    info = host_info()
    assert info["torch"] == str(torch.__version__)
    assert info["torch_threads"] == torch.get_num_threads()
    assert info["torch_cpu_capability"] == str(torch.backends.cpu.get_cpu_capability())
    assert set(info["isa"]) <= set(host.ISA_FLAGS)
    assert info["cpu_id"] is None or info["cpu_id"].count("/") == 2  # "vendor family/model/stepping"
    assert json.loads(json.dumps(info)) == info  # JSON- and weights_only-safe types only


def test_record_host_adds_an_entry_only_when_the_host_changes(monkeypatch):
    meta = record_host({}, 0)
    assert len(meta["hosts"]) == 1 and meta["hosts"][0]["from_step"] == 0
    assert record_host(meta, 50)["hosts"] == meta["hosts"]  # resumed on the same host: nothing new
    other = dict(host_info(), torch_cpu_capability="AVX2", isa=["avx2", "fma"])
    monkeypatch.setattr(host, "host_info", lambda: other)
    meta = record_host(meta, 120)
    assert [h["from_step"] for h in meta["hosts"]] == [0, 120]
    assert meta["hosts"][1]["torch_cpu_capability"] == "AVX2"
