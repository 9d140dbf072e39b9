"""PyTorch peer of joyra's VLA policy, for `cargo bench -p joyra-model --bench train_step`.

The same architecture as `model/src/{backbone,expert,layers}.rs`, written in plain eager
PyTorch: patch embedding + tied token embedding + learned positions, pre-RMSNorm transformer
blocks under the prefix-LM mask (no projection biases, tanh-GELU MLP), a final RMSNorm and the
tied LM head; the Perceiver action expert (sinusoidal τ → MLP, φ_s, φ_a = W3·SiLU(W1·a + W2·t),
latents [state, future, actions], per block AdaLN_z of the context, MHA with Q = h and
K, V = [h; z̃], MLP), a final RMSNorm and the velocity head. One train step is the stage-2 loss
(NLL + flow matching), backward and AdamW, as joyra's bench times it.

Run by hand only (never in CI), e.g.:
    python3 benches/peers/vla_torch.py --config small --batch 8 --threads 1 --reps 5
It prints one JSON line: {"config", "params", "threads", "batch", "ms_per_step", "reps"}.
"""

import argparse
import json
import math
import statistics
import time
import warnings

warnings.filterwarnings("ignore", message="Failed to initialize NumPy")

import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402
from torch import nn  # noqa: E402

ACTION_DIM = 32

CONFIGS = {
    "small": dict(image_size=64, n_cameras=2, patch_size=8, d_model=256, n_layers=4, n_heads=4,
                  d_ff=1024, vocab_size=2048, max_prefix_tokens=48, max_target_tokens=96,
                  horizon=16, expert_d_model=192, expert_layers=4, expert_heads=4,
                  expert_d_ff=768, n_future_tokens=8, time_embed_dim=64),
    "base": dict(image_size=128, n_cameras=3, patch_size=16, d_model=512, n_layers=8, n_heads=8,
                 d_ff=2048, vocab_size=4096, max_prefix_tokens=64, max_target_tokens=160,
                 horizon=32, expert_d_model=384, expert_layers=6, expert_heads=6,
                 expert_d_ff=1536, n_future_tokens=16, time_embed_dim=128),
}
EPS = 1e-5


class RmsNorm(nn.Module):
    def __init__(self, d):
        super().__init__()
        self.gain = nn.Parameter(torch.ones(d))

    def forward(self, x):
        return x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + EPS) * self.gain


class Mlp(nn.Module):
    def __init__(self, d, d_ff):
        super().__init__()
        self.fc1 = nn.Linear(d, d_ff)
        self.fc2 = nn.Linear(d_ff, d)

    def forward(self, x):
        return self.fc2(F.gelu(self.fc1(x), approximate="tanh"))


class Attention(nn.Module):
    def __init__(self, d, heads):
        super().__init__()
        self.heads = heads
        self.wq = nn.Linear(d, d, bias=False)
        self.wk = nn.Linear(d, d, bias=False)
        self.wv = nn.Linear(d, d, bias=False)
        self.wo = nn.Linear(d, d, bias=False)

    def forward(self, xq, xkv, mask=None):
        b, nq, d = xq.shape
        nk = xkv.shape[1]
        h = self.heads
        q = self.wq(xq).view(b, nq, h, d // h).transpose(1, 2)
        k = self.wk(xkv).view(b, nk, h, d // h).transpose(1, 2)
        v = self.wv(xkv).view(b, nk, h, d // h).transpose(1, 2)
        o = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        return self.wo(o.transpose(1, 2).reshape(b, nq, d))


class Block(nn.Module):
    def __init__(self, d, heads, d_ff):
        super().__init__()
        self.norm1 = RmsNorm(d)
        self.attn = Attention(d, heads)
        self.norm2 = RmsNorm(d)
        self.mlp = Mlp(d, d_ff)

    def forward(self, x, mask):
        xn = self.norm1(x)
        x = x + self.attn(xn, xn, mask)
        return x + self.mlp(self.norm2(x))


class PerceiverBlock(nn.Module):
    def __init__(self, d, heads, d_ff):
        super().__init__()
        self.norm_h = RmsNorm(d)
        self.ada_scale = nn.Linear(d, d)
        self.ada_shift = nn.Linear(d, d)
        self.attn = Attention(d, heads)
        self.norm2 = RmsNorm(d)
        self.mlp = Mlp(d, d_ff)

    def forward(self, h, z, cond):
        zt = F.layer_norm(z, z.shape[-1:], eps=EPS)
        zt = zt * (1 + self.ada_scale(cond)[:, None]) + self.ada_shift(cond)[:, None]
        hn = self.norm_h(h)
        h = h + self.attn(hn, torch.cat([hn, zt], 1))
        return h + self.mlp(self.norm2(h))


def time_features(tau, dim):
    half = dim // 2
    f = torch.exp(-torch.arange(half, dtype=torch.float32) / half * math.log(10000.0))
    a = 1000.0 * tau[:, None] * f[None]
    return torch.cat([a.sin(), a.cos()], -1)


class Vla(nn.Module):
    def __init__(self, c):
        super().__init__()
        d, de = c["d_model"], c["expert_d_model"]
        self.c = c
        patch_dim = 3 * c["patch_size"] ** 2
        max_seq = (c["n_cameras"] * (c["image_size"] // c["patch_size"]) ** 2
                   + c["max_prefix_tokens"] + c["max_target_tokens"])
        self.patch = nn.Linear(patch_dim, d)
        self.tok = nn.Parameter(torch.randn(c["vocab_size"], d) * 0.02)
        self.pos = nn.Parameter(torch.randn(max_seq, d) * 0.02)
        self.blocks = nn.ModuleList(Block(d, c["n_heads"], c["d_ff"]) for _ in range(c["n_layers"]))
        self.final_norm = RmsNorm(d)
        self.state_enc = nn.Linear(ACTION_DIM, de)
        self.act_in = nn.Linear(ACTION_DIM, de)
        self.act_time = nn.Linear(de, de, bias=False)
        self.act_out = nn.Linear(de, de)
        self.future = nn.Parameter(torch.randn(c["n_future_tokens"], de) * 0.02)
        self.act_pos = nn.Parameter(torch.randn(c["horizon"], de) * 0.02)
        self.time1 = nn.Linear(c["time_embed_dim"], de)
        self.time2 = nn.Linear(de, de)
        self.z_proj = nn.Linear(d, de)
        self.eblocks = nn.ModuleList(
            PerceiverBlock(de, c["expert_heads"], c["expert_d_ff"]) for _ in range(c["expert_layers"]))
        self.e_norm = RmsNorm(de)
        self.head = nn.Linear(de, ACTION_DIM)

    def forward(self, patches, tokens, n_prefix, ctx_len, targets, state, noisy, tau, flow_target):
        b = patches.shape[0]
        x = torch.cat([self.patch(patches), self.tok[tokens]], 1)
        t = x.shape[1]
        x = x + self.pos[:t]
        i = torch.arange(t)
        mask = (i[None, :] < n_prefix) | (i[None, :] <= i[:, None])
        for blk in self.blocks:
            x = blk(x, mask)
        hidden = self.final_norm(x)
        # Target j is predicted from the row before it; the first (BOS) carries no loss.
        nt = targets.shape[1]
        rows = hidden[:, n_prefix:n_prefix + nt - 1]
        nll = F.cross_entropy((rows @ self.tok.t()).reshape(-1, self.tok.shape[0]),
                              targets[:, 1:].reshape(-1))
        temb = self.time2(F.silu(self.time1(time_features(tau, self.c["time_embed_dim"]))))
        cond = F.silu(temb)
        s_tok = self.state_enc(state)[:, None]
        a = self.act_out(F.silu(self.act_in(noisy) + self.act_time(temb)[:, None])) + self.act_pos
        h = torch.cat([s_tok, self.future.expand(b, -1, -1), a], 1)
        z = self.z_proj(hidden[:, :ctx_len])
        for blk in self.eblocks:
            h = blk(h, z, cond)
        v = self.head(self.e_norm(h[:, 1 + self.c["n_future_tokens"]:]))
        return nll + F.mse_loss(v, flow_target)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--config", default="small", choices=sorted(CONFIGS))
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--reps", type=int, default=5)
    p.add_argument("--prefix-tokens", type=int, default=4, help="instruction tokens per example")
    p.add_argument("--target-tokens", type=int, default=7, help="target tokens per example")
    p.add_argument("--visible-targets", type=int, default=4, help="targets the expert sees")
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    c = CONFIGS[a.config]
    model = Vla(c)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4, weight_decay=0.01)
    b = a.batch
    n_img = c["n_cameras"] * (c["image_size"] // c["patch_size"]) ** 2
    n_prefix = n_img + a.prefix_tokens
    tokens = torch.randint(3, c["vocab_size"], (b, a.prefix_tokens + a.target_tokens))
    batch = dict(
        patches=torch.randn(b, n_img, 3 * c["patch_size"] ** 2),
        tokens=tokens,
        n_prefix=n_prefix,
        ctx_len=n_prefix + a.visible_targets,
        targets=tokens[:, a.prefix_tokens:],
        state=torch.randn(b, ACTION_DIM),
        noisy=torch.randn(b, c["horizon"], ACTION_DIM),
        tau=torch.rand(b),
        flow_target=torch.randn(b, c["horizon"], ACTION_DIM),
    )

    def step():
        opt.zero_grad(set_to_none=True)
        model(**batch).backward()
        opt.step()

    step()
    times = []
    for _ in range(a.reps):
        s = time.perf_counter()
        step()
        times.append(time.perf_counter() - s)
    print(json.dumps(dict(config=a.config, params=sum(x.numel() for x in model.parameters()),
                          threads=a.threads, batch=b, reps=a.reps,
                          ms_per_step=statistics.median(times) * 1e3)))


if __name__ == "__main__":
    main()
