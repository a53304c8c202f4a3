"""Peer of `cargo xtask bench lstm`: torch.nn.LSTMCell (input 48) unrolled over --unroll steps,
then backward through all of them, and the same through torch.nn.LSTM over the whole sequence;
prints the median time per unroll and cell-steps/s of each. Run with the same
--batch/--hidden/--unroll and thread count as the Rust bench, in one session."""
import argparse
import time

import torch

p = argparse.ArgumentParser()
p.add_argument("--batch", type=int, default=16)
p.add_argument("--hidden", type=int, default=256)
p.add_argument("--unroll", type=int, default=64)
p.add_argument("--seconds", type=float, default=5.0)
p.add_argument("--threads", type=int, default=2)
a = p.parse_args()
torch.set_num_threads(a.threads)
cell = torch.nn.LSTMCell(48, a.hidden)
lstm = torch.nn.LSTM(48, a.hidden)
xs = [torch.randn(a.batch, 48) for _ in range(a.unroll)]
xs_all = torch.stack(xs)


def cell_per_step():
    h = torch.zeros(a.batch, a.hidden)
    c = torch.zeros(a.batch, a.hidden)
    loss = 0.0
    for x in xs:
        h, c = cell(x, (h, c))
        loss = loss + h.pow(2).mean()
    loss.backward()


def whole_sequence():
    hs, _ = lstm(xs_all)
    hs.pow(2).mean(dim=(1, 2)).sum().backward()


def report(name, step):
    step()
    times = []
    t0 = time.perf_counter()
    while len(times) < 3 or (time.perf_counter() - t0 < a.seconds and len(times) < 200):
        t = time.perf_counter()
        step()
        times.append(time.perf_counter() - t)
    times.sort()
    med = times[len(times) // 2]
    print(
        f"lstm batch={a.batch} hidden={a.hidden} unroll={a.unroll} pytorch {torch.__version__} {name}: "
        f"{med * 1e3:.2f} ms per unroll (forward+backward), {a.batch * a.unroll / med:.0f} cell-steps/s"
    )


report("LSTMCell per step", cell_per_step)
report("nn.LSTM whole sequence", whole_sequence)
