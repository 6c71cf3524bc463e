"""Worker for the data-parallel meta-training test (one process per rank, gloo on the CPU)."""

import torch
import torch.distributed as dist

from mvstta import CascadeDepthLoss, MetaAuxTrainer, PhotometricConsistencyLoss
from mvstta.data.synthetic import textured_plane_scene
from mvstta.models import TinyMVSNet


def make(batch_size=2):
    torch.manual_seed(0)
    model = TinyMVSNet(layout="projection", base_channels=2).double().train()
    batch = textured_plane_scene(views=3, batch=batch_size, layout="projection", dtype=torch.float64, seed=7)
    trainer = MetaAuxTrainer(model, PhotometricConsistencyLoss(), CascadeDepthLoss(),
                             torch.optim.SGD(model.parameters(), lr=0.0), inner_steps=1, inner_lr=5.0)
    return model, batch, trainer


def shard(batch, rank):
    return {k: v[rank:rank + 1] for k, v in batch.items()}


def run(rank, world_size, init_file, out_file):
    torch.set_num_threads(1)  # two processes on a 2-core machine
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world_size)
    try:
        model, batch, trainer = make()
        trainer.compute_gradients(shard(batch, rank))
        if rank == 0:
            torch.save({n: p.grad.clone() for n, p in model.named_parameters()}, out_file)
        # Neither rank tears its connections down while the other may still use them (a rank that left
        # early made gloo abort the other with SIGABRT now and then).
        dist.barrier()
    finally:
        dist.destroy_process_group()
