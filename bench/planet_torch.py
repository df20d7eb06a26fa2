#!/usr/bin/python3
"""PlaNet's world-model update in PyTorch on the CPU, beside loca.hpp's.

The same computation as one world-model update of loca::PlaNet at the CPU configuration's sizes
(PlaNetCpuConfig: state observations of 10 numbers, h 32, a Gaussian z of 4 with standard
deviations softplus + 0.1, hidden 32, embedding 32, heads of 2 x 32, ReLU; planet_cpu_params:
16 sequences of 32 steps): the encoder over all B x L steps at once, per step the input layer,
PyTorch's GRUCell, prior and posterior, a reparameterised sample and the KL with 3 free nats per
step and sequence, then the decoder and the reward head over all B x L states at once (halves of
squared errors summed per frame, averaged), the backward pass, clipping at 1000 and Adam (1e-3,
eps 1e-4). Two choices favour PyTorch: loca.hpp's Rssm::loss decodes step by step (L calls on B
columns), and its timed update also draws the batch from the replay buffer and converts its
frames from bytes, where this script reuses fixed tensors. With `pixels`, the pixel
configuration's (PlaNetPixelConfig): h 64, z 16, hidden 64, 64 x 64 x 3 frames, an encoder of 4 convolutions (kernel 4,
stride 2; 8, 16, 32, 64 channels: an embedding of 256) and a decoder of a linear layer to 256 and
4 transposed convolutions (kernels 5, 5, 6, 6, stride 2; 32, 16, 8, 3 channels), ReLU between.
One thread, as the C++ benchmark. With the path of bench_planet it also runs that and prints the
ratio:

    /usr/bin/python3 bench/planet_torch.py [cpu|pixels] build/bench/bench_planet
    (Debian python3-torch: the system Python)
"""
import re
import subprocess
import sys
import time

import torch
import torch.nn.functional as F

INPUTS, A = 10, 2
SIZES = {"cpu": (32, 4, 32),            # PlaNetCpuConfig: h, z, hidden
         "pixels": (64, 16, 64)}        # PlaNetPixelConfig
H, Z, U = SIZES["cpu"]
B, L = 16, 32                           # planet_cpu_params
FREE_NATS = 3.0
DEPTH = 8                               # PlaNetPixelConfig::cnn_depth


def mlp(sizes, last_act=False):
    layers = []
    for i in range(len(sizes) - 1):
        layers.append(torch.nn.Linear(sizes[i], sizes[i + 1]))
        if i + 2 < len(sizes) or last_act:
            layers.append(torch.nn.ReLU())
    return torch.nn.Sequential(*layers)


class Unflatten(torch.nn.Module):
    def forward(self, x):
        return x.view(x.shape[0], -1, 1, 1)


def coders(pixels):
    """The encoder and decoder of the configuration, the embedding size and one observation's shape."""
    if not pixels:
        return mlp([INPUTS, U, 32], last_act=True), mlp([H + Z, U, U, INPUTS]), 32, (INPUTS,)
    d = DEPTH
    enc = torch.nn.Sequential(
        torch.nn.Conv2d(3, d, 4, 2), torch.nn.ReLU(), torch.nn.Conv2d(d, 2 * d, 4, 2), torch.nn.ReLU(),
        torch.nn.Conv2d(2 * d, 4 * d, 4, 2), torch.nn.ReLU(), torch.nn.Conv2d(4 * d, 8 * d, 4, 2), torch.nn.ReLU(),
        torch.nn.Flatten())
    dec = torch.nn.Sequential(
        torch.nn.Linear(H + Z, 32 * d), Unflatten(),
        torch.nn.ConvTranspose2d(32 * d, 4 * d, 5, 2), torch.nn.ReLU(), torch.nn.ConvTranspose2d(4 * d, 2 * d, 5, 2),
        torch.nn.ReLU(), torch.nn.ConvTranspose2d(2 * d, d, 6, 2), torch.nn.ReLU(), torch.nn.ConvTranspose2d(d, 3, 6, 2),
        torch.nn.Flatten())
    return enc, dec, 32 * d, (3, 64, 64)


def main():
    args = sys.argv[1:]
    config = args.pop(0) if args and args[0] in ("cpu", "pixels") else "cpu"
    global H, Z, U
    H, Z, U = SIZES[config]
    torch.set_num_threads(1)
    torch.manual_seed(1)
    enc, dec, E, shape = coders(config == "pixels")
    rew = mlp([H + Z, U, U, 1])
    lin_in = torch.nn.Linear(Z + A, U)
    gru = torch.nn.GRUCell(U, H)
    prior = mlp([H, U, 2 * Z])
    post = mlp([H + E, U, 2 * Z])
    modules = torch.nn.ModuleList([enc, dec, rew, lin_in, gru, prior, post])
    opt = torch.optim.Adam(modules.parameters(), lr=1e-3, eps=1e-4)
    obs = torch.rand(L * B, *shape) - 0.5
    act = torch.rand(L, B, A) * 2 - 1
    rwd = torch.rand(L, B, 1)

    def gaussian(stats):
        return stats[:, :Z], F.softplus(stats[:, Z:]) + 0.1

    def update():
        e = enc(obs).view(L, B, E)
        target = obs.view(L, B, -1)
        h = torch.zeros(B, H)
        z = torch.zeros(B, Z)
        lk = 0.0
        feats = []
        for t in range(L):
            h = gru(F.relu(lin_in(torch.cat([z, act[t]], 1))), h)
            pm, ps = gaussian(prior(h))
            qm, qs = gaussian(post(torch.cat([h, e[t]], 1)))
            z = qm + qs * torch.randn_like(qs)
            feats.append(torch.cat([h, z], 1))
            kl = (torch.log(ps / qs) + (qs ** 2 + (qm - pm) ** 2) / (2 * ps ** 2) - 0.5).sum(1)
            lk = lk + torch.clamp(kl, min=FREE_NATS).mean()
        hz = torch.cat(feats, 0)  # (L B) x (H + Z), time-major as obs
        lo = 0.5 * ((dec(hz) - target.view(L * B, -1)) ** 2).sum(1).mean()
        lr = 0.5 * ((rew(hz) - rwd.view(L * B, 1)) ** 2).sum(1).mean()
        loss = lo + lr + lk / L
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(modules.parameters(), 1000.0)
        opt.step()

    update()
    calls, start = 0, time.perf_counter()
    while time.perf_counter() - start < 5.0:
        update()
        calls += 1
    rate = calls / (time.perf_counter() - start)
    print(f"PyTorch {torch.__version__} world-model updates/s, {config} (B {B} x L {L}): {rate:.2f} updates/s")
    if args:
        out = subprocess.run([args[0], config], capture_output=True, text=True, check=True).stdout
        m = re.search(r"world-model updates/s, " + config + r" \(B \d+ x L \d+\): ([\d.]+) updates/s", out)
        if not m:
            sys.exit("planet_torch.py: no world-model line in the output of " + args[0])
        ours = float(m.group(1))
        print(f"loca.hpp world-model updates/s, {config}: {ours:.2f} updates/s")
        print(f"loca.hpp against PyTorch, world-model update, {config}: {ours / rate:.1f} x")


if __name__ == "__main__":
    main()
