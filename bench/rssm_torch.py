#!/usr/bin/python3
"""The RSSM forward pass of CEM planning in PyTorch on the CPU, beside loca.hpp's.

The same computation as loca::Rssm::imagine at the CPU configuration's sizes (h 32, z 4, hidden
32, 2 actions; J 150 candidates over H 15 steps): the candidates are the batch, each step is the
input layer, PyTorch's GRUCell, the prior (sampled) and the two-layer reward head. One thread, as
the C++ benchmark. With the path of bench_planet it also runs that and prints the ratio:

    /usr/bin/python3 bench/rssm_torch.py build/bench/bench_planet   (Debian python3-torch: the system Python)
"""
import re
import subprocess
import sys
import time

import torch

H, Z, U, A = 32, 4, 32, 2      # PlaNetCpuConfig
J, HORIZON = 150, 15           # planet_cpu_params(): candidates, horizon


def main():
    torch.set_num_threads(1)
    torch.manual_seed(1)
    lin_in = torch.nn.Linear(Z + A, U)
    gru = torch.nn.GRUCell(U, H)
    prior1, prior2 = torch.nn.Linear(H, U), torch.nn.Linear(U, 2 * Z)
    rew1, rew2, rew3 = torch.nn.Linear(H + Z, U), torch.nn.Linear(U, U), torch.nn.Linear(U, 1)
    actions = torch.rand(HORIZON, J, A) * 2 - 1

    @torch.no_grad()
    def imagine():
        h = torch.zeros(J, H)
        z = torch.zeros(J, Z)
        total = torch.zeros(J)
        for k in range(HORIZON):
            u = torch.relu(lin_in(torch.cat([z, actions[k]], dim=1)))
            h = gru(u, h)
            stats = prior2(torch.relu(prior1(h)))
            mean, std = stats[:, :Z], torch.nn.functional.softplus(stats[:, Z:]) + 0.1
            z = mean + std * torch.randn_like(std)
            hz = torch.cat([h, z], dim=1)
            total += rew3(torch.relu(rew2(torch.relu(rew1(hz))))).squeeze(1)
        return total

    imagine()
    calls, start = 0, time.perf_counter()
    while time.perf_counter() - start < 2.0:
        imagine()
        calls += 1
    rate = calls * J * HORIZON / (time.perf_counter() - start)
    print(f"PyTorch {torch.__version__} RSSM transitions/s in CEM planning, cpu (J {J}, H {HORIZON}): {rate:.0f} transitions/s")
    if len(sys.argv) > 1:
        out = subprocess.run([sys.argv[1], "cpu"], capture_output=True, text=True, check=True).stdout
        m = re.search(r"RSSM transitions/s in CEM planning, cpu \(J \d+, H \d+\): (\d+) transitions/s", out)
        if not m:
            sys.exit("rssm_torch.py: no planning line in the output of " + sys.argv[1])
        ours = float(m.group(1))
        print(f"loca.hpp RSSM transitions/s in CEM planning, cpu: {ours:.0f} transitions/s")
        print(f"loca.hpp against PyTorch, CEM planning, cpu: {ours / rate:.1f} x")


if __name__ == "__main__":
    main()
