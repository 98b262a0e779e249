"""DDP: two CPU processes under ``torchrun`` (gloo, loopback) train a few steps and end with identical weights.

This file is also the worker script: ``torchrun ... tests/train/test_ddp.py ROOT OUT`` trains and writes each
rank's final weights and the batches it drew.
"""
from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[2]
STEPS = 3


def _worker(root: str, out: str) -> None:
    from safetensors.torch import save_file

    from egomotion.train.config import TrainConfig
    from egomotion.train.trainer import Trainer, close_distributed

    torch.set_num_threads(1)
    config = TrainConfig(data=[root], out=out, size=(112, 32), batch_size=1, steps=STEPS, refine_from_step=1,
                         tensorboard=False, progress=False, log_every=1, threads=1, seed=4)
    trainer = Trainer(config)
    rank = trainer.dist.rank
    Path(out).mkdir(parents=True, exist_ok=True)

    def weights() -> dict[str, torch.Tensor]:
        return {f"{name}.{k}": v.detach().clone().contiguous() for name, module in trainer.networks.modules().items()
                for k, v in module.state_dict().items()}

    save_file(weights(), str(Path(out) / f"rank{rank}_initial.safetensors"))
    batches = [[int(v) for v in batch["index"].flatten()] for batch in trainer.loader()]
    trainer.run()
    save_file(weights(), str(Path(out) / f"rank{rank}.safetensors"))
    (Path(out) / f"rank{rank}.json").write_text(json.dumps({"world_size": trainer.dist.world_size, "batches": batches}))
    close_distributed()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_cpu_processes_train_in_ddp_to_identical_weights(tmp_path, sample_root):
    from safetensors.torch import load_file

    from egomotion.models import load_checkpoint

    src = sample_root / "sequences" / "06"
    seq = tmp_path / "kitti" / "sequences" / "06"
    for cam in ("image_0", "image_1"):
        (seq / cam).mkdir(parents=True)
        for i in range(4):
            (seq / cam / f"{i:06d}.png").symlink_to(src / cam / f"{i:06d}.png")
    shutil.copy(src / "calib.txt", seq / "calib.txt")
    out = tmp_path / "out"
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1", "GLOO_SOCKET_IFNAME": "lo",
           "MASTER_ADDR": "127.0.0.1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nnodes", "1", "--nproc-per-node", "2",
           "--master-addr", "127.0.0.1", "--master-port", str(_free_port()), __file__, str(tmp_path / "kitti"), str(out)]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]

    info = [json.loads((out / f"rank{r}.json").read_text()) for r in (0, 1)]
    assert all(i["world_size"] == 2 for i in info)
    assert info[0]["batches"] != info[1]["batches"]  # each rank trained on its own samples
    w0, w1 = load_file(str(out / "rank0.safetensors")), load_file(str(out / "rank1.safetensors"))
    assert set(w0) == set(w1)
    for key in w0:
        assert torch.equal(w0[key], w1[key]), key
    initial = load_file(str(out / "rank0_initial.safetensors"))
    assert sum(not torch.equal(initial[k], w0[k]) for k in w0) > len(w0) // 2  # training moved the weights
    ckpt = load_checkpoint(out / "last.ckpt")  # rank 0's checkpoint holds the same weights
    assert ckpt.step == STEPS
    assert torch.equal(ckpt.networks.flow.state_dict()["net.conv1.0.weight"], w0["flow.net.conv1.0.weight"])
    log = [json.loads(line) for line in (out / "train_log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == [1, 2, 3] and log[-1]["phase"] == "refinement"


if __name__ == "__main__":
    _worker(sys.argv[1], sys.argv[2])
