#!/usr/bin/python3
"""DreamerV2's world-model update in PyTorch on the CPU, beside loca.hpp's.

The same computation as one world-model update of loca::DreamerV2 at the CPU configuration's
sizes (DreamerV2CpuConfig: state observations of 10 numbers, h 64, 8 categorical variables of 8
classes, hidden 64, embedding 64, heads of 2 x 64, ELU; dreamerv2_cpu_params: 16 sequences of 16
steps): the encoder, PyTorch's GRUCell, prior and posterior, one-hot samples with
straight-through gradients, the decoder and reward head, KL balancing 0.8 with 1 free nat of the
mean, the backward pass, clipping at 100 and Adam. With `pixels`, the pixel configuration's
(DreamerV2PixelConfig): 64 x 64 x 3 frames, an encoder of 4 convolutions (kernel 4, stride 2;
8, 16, 32, 64 channels: an embedding of 256) and a decoder of a linear layer to 256 and 4
transposed convolutions (kernels 5, 5, 6, 6, stride 2; 32, 16, 8, 3 channels), ELU between. The
encoder and decoder see all B x L steps at once, where loca.hpp's Rssm::loss decodes step by step
(L calls on B columns): a choice that favours PyTorch. One thread, as the C++ benchmark. With the path of bench_dreamer it also runs that and prints the ratio:

    /usr/bin/python3 bench/dreamer_torch.py [cpu|pixels] build/bench/bench_dreamer
    (Debian python3-torch: the system Python)
"""
import re
import subprocess
import sys
import time

import torch
import torch.nn.functional as F

INPUTS, H, V, K, U, A = 10, 64, 8, 8, 64, 2   # DreamerV2CpuConfig
Z = V * K
B, L = 16, 16                                   # dreamerv2_cpu_params
DEPTH = 8                                       # DreamerV2PixelConfig::cnn_depth


def mlp(sizes, last_act=False):
    layers = []
    for i in range(len(sizes) - 1):
        layers.append(torch.nn.Linear(sizes[i], sizes[i + 1]))
        if i + 2 < len(sizes) or last_act:
            layers.append(torch.nn.ELU())
    return torch.nn.Sequential(*layers)


class Unflatten(torch.nn.Module):
    def forward(self, x):
        return x.view(x.shape[0], -1, 1, 1)


def coders(pixels):
    """The encoder and decoder of the configuration, the embedding size and one observation's shape."""
    if not pixels:
        return mlp([INPUTS, U, 64], last_act=True), mlp([H + Z, U, U, INPUTS]), 64, (INPUTS,)
    d = DEPTH
    enc = torch.nn.Sequential(
        torch.nn.Conv2d(3, d, 4, 2), torch.nn.ELU(), torch.nn.Conv2d(d, 2 * d, 4, 2), torch.nn.ELU(),
        torch.nn.Conv2d(2 * d, 4 * d, 4, 2), torch.nn.ELU(), torch.nn.Conv2d(4 * d, 8 * d, 4, 2), torch.nn.ELU(),
        torch.nn.Flatten())
    dec = torch.nn.Sequential(
        torch.nn.Linear(H + Z, 32 * d), Unflatten(),
        torch.nn.ConvTranspose2d(32 * d, 4 * d, 5, 2), torch.nn.ELU(), torch.nn.ConvTranspose2d(4 * d, 2 * d, 5, 2),
        torch.nn.ELU(), torch.nn.ConvTranspose2d(2 * d, d, 6, 2), torch.nn.ELU(), torch.nn.ConvTranspose2d(d, 3, 6, 2),
        torch.nn.Flatten())
    return enc, dec, 32 * d, (3, 64, 64)


def main():
    args = sys.argv[1:]
    config = args.pop(0) if args and args[0] in ("cpu", "pixels") else "cpu"
    torch.set_num_threads(1)
    torch.manual_seed(1)
    enc, dec, E, shape = coders(config == "pixels")
    rew = mlp([H + Z, U, U, 1])
    lin_in = torch.nn.Linear(Z + A, U)
    gru = torch.nn.GRUCell(U, H)
    prior = mlp([H, U, Z])
    post = mlp([H + E, U, Z])
    modules = torch.nn.ModuleList([enc, dec, rew, lin_in, gru, prior, post])
    opt = torch.optim.Adam(modules.parameters(), lr=3e-4, eps=1e-5)
    obs = torch.rand(L * B, *shape) - 0.5
    act = torch.rand(L, B, A) * 2 - 1
    rwd = torch.rand(L, B, 1)

    def sample(logits):
        probs = torch.softmax(logits.view(B, V, K), -1)
        onehot = F.one_hot(torch.multinomial(probs.view(-1, K), 1).squeeze(1), K).view(B, V, K).float()
        return (onehot + probs - probs.detach()).view(B, Z)

    def kl(p_logits, q_logits):  # KL(p || q) summed over the variables, per sequence
        lp = torch.log_softmax(p_logits.view(B, V, K), -1)
        lq = torch.log_softmax(q_logits.view(B, V, K), -1)
        return (lp.exp() * (lp - lq)).sum((1, 2))

    def update():
        e = enc(obs).view(L, B, E)
        h = torch.zeros(B, H)
        z = torch.zeros(B, Z)
        k_prior = k_post = 0.0
        feats = []
        for t in range(L):
            h = gru(F.elu(lin_in(torch.cat([z, act[t]], 1))), h)
            pl = prior(h)
            ql = post(torch.cat([h, e[t]], 1))
            z = sample(ql)
            feats.append(torch.cat([h, z], 1))
            k_prior = k_prior + kl(ql.detach(), pl).mean()
            k_post = k_post + kl(ql, pl.detach()).mean()
        hz = torch.cat(feats, 0)  # (L B) x (H + Z), time-major as obs
        lo = 0.5 * ((dec(hz) - obs.view(L * B, -1)) ** 2).sum(1).mean()
        lr = 0.5 * ((rew(hz) - rwd.view(L * B, 1)) ** 2).sum(1).mean()
        klt = 0.8 * torch.clamp(k_prior / L, min=1.0) + 0.2 * torch.clamp(k_post / L, min=1.0)
        loss = lo + lr + klt
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(modules.parameters(), 100.0)
        opt.step()

    update()
    calls, start = 0, time.perf_counter()
    while time.perf_counter() - start < 3.0:
        update()
        calls += 1
    rate = calls / (time.perf_counter() - start)
    print(f"PyTorch {torch.__version__} world-model updates/s, {config} (B {B} x L {L}): {rate:.2f} updates/s")
    if args:
        out = subprocess.run([args[0], config], capture_output=True, text=True, check=True).stdout
        m = re.search(r"world-model updates/s, " + config + r" \(B \d+ x L \d+\): ([\d.]+) updates/s", out)
        if not m:
            sys.exit("dreamer_torch.py: no world-model line in the output of " + args[0])
        ours = float(m.group(1))
        print(f"loca.hpp world-model updates/s, {config}: {ours:.2f} updates/s")
        print(f"loca.hpp against PyTorch, world-model update, {config}: {ours / rate:.1f} x")


if __name__ == "__main__":
    main()
