"""One training epoch of the maze DPF in plain PyTorch: the comparison row of BENCHMARKS.md
("Maze DPF, one training epoch").

The same layers as sdpf's maze model (docs/maze.md): observation encoder 3x3 stride-2
convolutions 3 -> 16 -> 32 -> 64 with ReLU, dropout 0.2, dense 576 -> 128 with ReLU; state
encoder 4 -> 16 -> 32 -> 64 -> 128; decoder dense 128 -> 576, transposed convolutions
64 -> 32 -> 16 -> 3 (206,323 parameters). The same filter: odometry motion with Gaussian
noise, cosine likelihood -ln(1e-8 + 1 - cos), normalised log-weights, the weighted-mean
estimate, soft resampling (alpha 0.5) when any trajectory's ESS falls below N / 2. The same
loss: mean squared error of the estimate over every step + 0.1 x the auto-encoder's mean
squared error, Adam, batches of 8 trajectories. Random data of the right shapes (the time per
epoch does not depend on the values). One warm-up epoch, then one timed epoch and one
forward-only pass.

    python3 maze_epoch_torch.py TRAJECTORIES STEPS PARTICLES THREADS
    python3 maze_epoch_torch.py 96 100 100 2
"""
import math
import resource
import sys
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

torch.manual_seed(0)
n_traj, T, N = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
threads = int(sys.argv[4]) if len(sys.argv) > 4 else 2
torch.set_num_threads(threads)
B = 8


class Net(nn.Module):
    def __init__(s):
        super().__init__()
        s.c = nn.ModuleList([nn.Conv2d(3, 16, 3, 2, 1), nn.Conv2d(16, 32, 3, 2, 1), nn.Conv2d(32, 64, 3, 2, 1)])
        s.efc = nn.Linear(576, 128)
        s.se = nn.Sequential(nn.Linear(4, 16), nn.ReLU(), nn.Linear(16, 32), nn.ReLU(),
                             nn.Linear(32, 64), nn.ReLU(), nn.Linear(64, 128))
        s.dfc = nn.Linear(128, 576)
        s.d = nn.ModuleList([nn.ConvTranspose2d(64, 32, 3, 2, 1, 1), nn.ConvTranspose2d(32, 16, 3, 2, 1, 1),
                             nn.ConvTranspose2d(16, 3, 3, 2, 1, 1)])
        s.drop = nn.Dropout(0.2)

    def enc(s, x):
        for c in s.c:
            x = F.relu(c(x))
        return F.relu(s.efc(s.drop(x.flatten(1))))

    def dec(s, e):
        h = F.relu(s.dfc(e)).view(-1, 64, 3, 3)
        h = F.relu(s.d[0](h))
        h = F.relu(s.d[1](h))
        return s.d[2](h)


net = Net()
print("parameters", sum(p.numel() for p in net.parameters()), file=sys.stderr)
opt = torch.optim.Adam(net.parameters(), lr=3e-4)
span = torch.tensor([1000.0, 500.0, 2 * math.pi])
shift = torch.tensor([0.0, 0.0, math.pi])
noise = torch.tensor([20.0, 20.0, 0.5])
imgs = torch.randn(n_traj, T, 3, 24, 24)
states = torch.rand(n_traj, T, 3) * span - shift
acts = torch.randn(n_traj, T, 3) * torch.tensor([20.0, 5.0, 0.3])


def epoch(train=True):
    for b0 in range(0, n_traj, B):
        x, s, a = imgs[b0:b0 + B], states[b0:b0 + B], acts[b0:b0 + B]
        b = x.shape[0]
        e = net.enc(x.reshape(-1, 3, 24, 24))
        ae = F.mse_loss(net.dec(e), x.reshape(-1, 3, 24, 24)) if train else 0.0
        e = F.normalize(e.view(b, T, 128), dim=-1, eps=1e-6)
        p = torch.rand(b, N, 3) * span - shift
        lw = torch.full((b, N), -math.log(N))
        sup = 0.0
        for t in range(T):
            if t > 0:
                w = p[..., 2]
                c, sn = torch.cos(w), torch.sin(w)
                at = a[:, t].unsqueeze(1)
                p = torch.stack([p[..., 0] + c * at[..., 0] + sn * at[..., 1],
                                 p[..., 1] + sn * at[..., 0] - c * at[..., 1],
                                 p[..., 2] + at[..., 2]], -1)
                p = p + torch.randn_like(p) * noise
            f = torch.stack([(p[..., 0] - 500) / 250, (p[..., 1] - 250) / 250,
                             torch.cos(p[..., 2]), torch.sin(p[..., 2])], -1)
            se = F.normalize(net.se(f), dim=-1, eps=1e-6)
            cos = (se * e[:, t].unsqueeze(1)).sum(-1)
            lw = lw - torch.log(1e-8 + 1 - cos)
            lw = lw - torch.logsumexp(lw, 1, keepdim=True)
            wt = lw.exp()
            xy = (wt.unsqueeze(-1) * p[..., :2]).sum(1)
            sup = sup + ((xy - s[:, t, :2]) ** 2).sum(-1).mean()
            ess = 1.0 / (wt ** 2).sum(1)
            if (ess < 0.5 * N).any():
                q = 0.5 * wt + 0.5 / N
                u = (torch.arange(N) + torch.rand(b, 1)) / N
                idx = torch.searchsorted(torch.cumsum(q.detach(), 1), u).clamp(max=N - 1)
                p = torch.gather(p, 1, idx.unsqueeze(-1).expand(-1, -1, 3))
                nw = torch.gather(wt, 1, idx) / torch.gather(q, 1, idx)
                lw = torch.log(nw / nw.sum(1, keepdim=True))
        loss = sup / T + 0.1 * ae
        if train:
            opt.zero_grad()
            loss.backward()
            opt.step()


net.train()
epoch()
t0 = time.time()
epoch()
dt = time.time() - t0
net.eval()
t1 = time.time()
with torch.no_grad():
    epoch(False)
fwd = time.time() - t1
rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
print(f"torch {torch.__version__}, {threads} threads: epoch {dt:.2f} s, {n_traj * T / dt:.0f} images/s, "
      f"forward only {fwd:.2f} s, peak RSS {rss / 1e6:.0f} MB")
