"""PyTorch reference of midl-agents' baselines bench (``crates/midl-agents/benches/baselines.rs``).

The model-free baselines at URLB's sizes (``agent/ddpg.yaml``): walker's 24 observation and 6
action features, batch 1024, hidden 1024, 3-step returns, in float32, written from the
computations the cases name (URLB's agents, as midl reads them):

- ``ddpg_update``: one DDPG update on a batch without skills. Actor: ``Linear(24, 1024) ->
  LayerNorm -> tanh -> Linear(1024, 1024) -> ReLU -> Linear(1024, 6) -> tanh``; critic: trunk
  ``Linear(24 + 6, 1024) -> LayerNorm -> tanh``, two heads ``Linear(1024, 1024) -> ReLU ->
  Linear(1024, 1)``, a target copy. The TD target ``r + d·min(Q1', Q2')(s', a')`` with ``a'``
  the actor's mean plus noise of std 0.2 clipped at 0.3, the critic's step on ``Σ MSE``, the
  actor's step on ``−mean min(Q1, Q2)(s, μ(s) + clipped noise)``, Adam at 1e-4, then the target
  moved by 0.01.
- ``ddpg_update_sf``: the same with 10-dim task vectors appended to the inputs and APS's
  successor-feature critic (heads of 10 outputs, ``Q = ⟨w, ψ⟩``).
- ``<reward>_update_reward``: a reward's representation step on the batch, then its reward of
  the batch under ``torch.no_grad``: ``disagreement`` (5 models ``[s, a] -> 1024 -> s'``, mean
  L2 error, the mean over features of the variance), ``icm`` (forward and inverse models of
  1024, ``log(1 + ‖s' − f‖)``), ``rnd`` (batch-normalised, clamped ``s`` into a predictor and a
  fixed target ``-> 1024 -> 1024 -> 512``, the error over its running standard deviation),
  ``apt`` (ICM on a ``Linear(24, 512) -> LayerNorm -> tanh`` trunk, the k-NN particle entropy of
  the trunk of ``s``, k 12), ``diayn`` (a discriminator ``s' -> 1024 -> 1024 -> 16``, cross
  entropy, ``log q(z|s') + log 16``), ``aps`` (``φ: s' -> 1024 -> 1024 -> 10``, the successor
  feature loss, particle entropy of ``φ`` with the running mean plus ``⟨w, φ/‖φ‖⟩``), ``cic``
  (state, skill and prediction networks ``-> 1024 -> 1024 -> 64``, the NCE loss at temperature
  0.5, the particle entropy of the state network's ``s'``, k 16, over the running variance),
  ``smm`` (a VAE of ``[s, z]`` 150-150 with a 128 code and a discriminator ``s -> 1024 -> 1024 ->
  4``, both stepped, the reward from their passes).

The k-NN distances are ``torch.cdist`` of the batch with itself, their ``k`` smallest
``torch.topk``. Adam is PyTorch's fused implementation (``fused=True``), as ``torch_core.py``.
Inputs are standard normal draws (actions uniform in [-1, 1], skills from each method's prior),
made once; only the calls are timed.

    python bench/torch_baselines.py --threads 1
"""

import math

import timing

CASES = [
    "ddpg_update",
    "ddpg_update_sf",
    "disagreement_update_reward",
    "icm_update_reward",
    "rnd_update_reward",
    "apt_update_reward",
    "diayn_update_reward",
    "aps_update_reward",
    "cic_update_reward",
    "smm_update_reward",
]
OBS, ACT, B, H = 24, 6, 1024, 1024

args = timing.parse(__doc__.splitlines()[0], CASES)
torch = timing.import_torch(args.threads)
nn = torch.nn
F = torch.nn.functional


def adam(params, lr=1e-4):
    return torch.optim.Adam(params, lr=lr, fused=True)


def mlp(*dims, out=None):
    """``dims[0] -> ... -> dims[-1]`` with ReLU between, and ``out`` after the last layer."""
    layers = []
    for i in range(len(dims) - 1):
        layers.append(nn.Linear(dims[i], dims[i + 1]))
        if i + 2 < len(dims):
            layers.append(nn.ReLU())
    if out is not None:
        layers.append(out)
    return nn.Sequential(*layers)


def trunk(i, o):
    return nn.Sequential(nn.Linear(i, o), nn.LayerNorm(o), nn.Tanh())


class Actor(nn.Module):
    def __init__(self, skill):
        super().__init__()
        self.trunk = trunk(OBS + skill, H)
        self.policy = mlp(H, H, ACT, out=nn.Tanh())

    def forward(self, x):
        return self.policy(self.trunk(x))


class Critic(nn.Module):
    def __init__(self, skill, q_dim):
        super().__init__()
        self.trunk = trunk(OBS + skill + ACT, H)
        self.q1, self.q2 = mlp(H, H, q_dim), mlp(H, H, q_dim)

    def forward(self, x, w=None):
        h = self.trunk(x)
        q1, q2 = self.q1(h), self.q2(h)
        if w is not None:
            q1, q2 = (q1 * w).sum(1, keepdim=True), (q2 * w).sum(1, keepdim=True)
        return q1, q2


def noisy(mu):
    eps = (torch.randn_like(mu) * 0.2).clamp(-0.3, 0.3)
    return (mu + eps).clamp(-1.0, 1.0)


s, s_next = torch.randn(B, OBS), torch.randn(B, OBS)
a = torch.rand(B, ACT) * 2 - 1
r = torch.randn(B, 1)
d = torch.full((B, 1), 0.99**3)


def one_hot(n):
    return F.one_hot(torch.randint(n, (B,)), n).float()


def sphere(n):
    w = torch.randn(B, n)
    return w / w.norm(dim=1, keepdim=True)


timer = timing.Timer(args.threads, args.quick, warmup_s=3.0, measure_s=10.0, min_samples=10)

for case, skill in [("ddpg_update", None), ("ddpg_update_sf", sphere(10))]:
    if case not in args.only:
        continue
    k = 0 if skill is None else skill.shape[1]
    actor = Actor(k)
    critic = Critic(k, 1 if skill is None else k)
    target = Critic(k, 1 if skill is None else k)
    target.load_state_dict(critic.state_dict())
    actor_opt, critic_opt = adam(actor.parameters()), adam(critic.parameters())
    obs = s if skill is None else torch.cat([s, skill], 1)
    nxt = s_next if skill is None else torch.cat([s_next, skill], 1)

    def update(actor=actor, critic=critic, target=target, actor_opt=actor_opt,
               critic_opt=critic_opt, obs=obs, nxt=nxt, w=skill):
        with torch.no_grad():
            a2 = noisy(actor(nxt))
            t1, t2 = target(torch.cat([nxt, a2], 1), w)
            y = r + d * torch.min(t1, t2)
        q1, q2 = critic(torch.cat([obs, a], 1), w)
        critic_loss = F.mse_loss(q1, y) + F.mse_loss(q2, y)
        critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        critic_opt.step()
        act = noisy(actor(obs))
        q1, q2 = critic(torch.cat([obs, act], 1), w)
        actor_loss = -torch.min(q1, q2).mean()
        actor_opt.zero_grad(set_to_none=True)
        actor_loss.backward()
        actor_opt.step()
        with torch.no_grad():
            for p, tp in zip(critic.parameters(), target.parameters()):
                tp.lerp_(p, 0.01)

    timer.time(case, update)


class Rms:
    """A running mean and variance merged batch by batch, from M 0, S 1 and a count of 1e-4."""

    def __init__(self):
        self.m, self.s, self.n = torch.zeros(1), torch.ones(1), 1e-4

    def __call__(self, x):
        bs = x.shape[0]
        delta = x.mean(0) - self.m
        tot = self.n + bs
        self.s = (self.s * self.n + x.var(0) * bs + delta**2 * self.n * bs / tot) / tot
        self.m = self.m + delta * bs / tot
        self.n = tot
        return self.m, self.s


def pbe(rep, k, rms, divide_by, clip):
    """The k-NN particle entropy of the batch ``rep`` against itself, averaged over the k."""
    dist = torch.cdist(rep, rep)
    knn, _ = dist.topk(k, dim=1, largest=False)
    flat = knn.reshape(-1, 1)
    if rms is not None:
        m, v = rms(flat)
        flat = flat / (m if divide_by == "mean" else v)
    flat = torch.clamp(flat - clip, min=0.0)
    return torch.log1p(flat.reshape(B, k).mean(1, keepdim=True))


def norm_err(x, y):
    return (x - y).norm(dim=1, keepdim=True)


# Each case is timed where it is defined: its function reads the block's own names (`opt`,
# `fwd`, ...), which the next block binds again.

if "disagreement_update_reward" in args.only:
    models = nn.ModuleList([mlp(OBS + ACT, H, OBS) for _ in range(5)])
    opt = adam(models.parameters())
    sa = torch.cat([s, a], 1)

    def disagreement():
        loss = torch.cat([norm_err(s_next, m(sa)) for m in models], 1).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        with torch.no_grad():
            preds = torch.stack([m(sa) for m in models])
            return preds.var(0).mean(1, keepdim=True)

    timer.time("disagreement_update_reward", disagreement)


def icm_nets(rep):
    return mlp(rep + ACT, H, rep), mlp(2 * rep, H, ACT, out=nn.Tanh())


if "icm_update_reward" in args.only:
    fwd, bwd = icm_nets(OBS)
    opt = adam(list(fwd.parameters()) + list(bwd.parameters()))
    sa, ss = torch.cat([s, a], 1), torch.cat([s, s_next], 1)

    def icm():
        loss = norm_err(s_next, fwd(sa)).mean() + norm_err(a, bwd(ss)).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        with torch.no_grad():
            return torch.log1p(norm_err(s_next, fwd(sa)))

    timer.time("icm_update_reward", icm)

if "rnd_update_reward" in args.only:
    pred, targ = mlp(OBS, H, H, 512), mlp(OBS, H, H, 512)
    for p in targ.parameters():
        p.requires_grad_(False)
    opt = adam(pred.parameters())
    rms = Rms()

    def normalise(x):
        return ((x - x.mean(0)) / (x.var(0, unbiased=False) + 1e-5).sqrt()).clamp(-5, 5)

    def rnd():
        x = normalise(s)
        loss = (targ(x) - pred(x)).square().mean(1).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        with torch.no_grad():
            e = (targ(x) - pred(x)).square().mean(1, keepdim=True)
            _, v = rms(e)
            return e / (v.sqrt() + 1e-8)

    timer.time("rnd_update_reward", rnd)

if "apt_update_reward" in args.only:
    tr = trunk(OBS, 512)
    fwd, bwd = icm_nets(512)
    opt = adam(list(tr.parameters()) + list(fwd.parameters()) + list(bwd.parameters()))

    def apt():
        h, hn = tr(s), tr(s_next)
        loss = (norm_err(hn, fwd(torch.cat([h, a], 1))).mean()
                + norm_err(a, bwd(torch.cat([h, hn], 1))).mean())
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        with torch.no_grad():
            return pbe(tr(s), 12, None, None, 0.0)

    timer.time("apt_update_reward", apt)

if "diayn_update_reward" in args.only:
    disc = mlp(OBS, H, H, 16)
    opt = adam(disc.parameters())
    z = one_hot(16)
    zi = z.argmax(1)

    def diayn():
        loss = F.cross_entropy(disc(s_next), zi)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        with torch.no_grad():
            lp = F.log_softmax(disc(s_next), 1)
            return lp.gather(1, zi[:, None]) + math.log(16)

    timer.time("diayn_update_reward", diayn)

if "aps_update_reward" in args.only:
    phi = mlp(OBS, H, H, 10)
    opt = adam(phi.parameters())
    w = sphere(10)
    rms = Rms()

    def aps():
        loss = -(F.normalize(phi(s_next), dim=1) * w).sum(1).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        with torch.no_grad():
            f = phi(s_next)
            ent = pbe(f, 12, rms, "mean", 1e-4)
            return ent + (F.normalize(f, dim=1) * w).sum(1, keepdim=True)

    timer.time("aps_update_reward", aps)

if "cic_update_reward" in args.only:
    state, skill_net, pred = mlp(OBS, H, H, 64), mlp(64, H, H, 64), mlp(128, H, H, 64)
    opt = adam(list(state.parameters()) + list(skill_net.parameters()) + list(pred.parameters()))
    z = torch.rand(B, 64)
    rms = Rms()

    def cic():
        q = F.normalize(skill_net(z), dim=1)
        k = F.normalize(pred(torch.cat([state(s), state(s_next)], 1)), dim=1)
        cov = q @ k.T / 0.5
        neg = torch.clamp(cov.exp().sum(1) - math.exp(2.0), min=1e-6)
        loss = (torch.log(neg + 1e-6) - (q * k).sum(1) / 0.5).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        with torch.no_grad():
            return pbe(state(s_next), 16, rms, "variance", 5e-4)

    timer.time("cic_update_reward", cic)

if "smm_update_reward" in args.only:
    enc = mlp(OBS + 4, 150, 150, out=nn.ReLU())
    mu_net, lv_net = nn.Linear(150, 128), nn.Linear(150, 128)
    dec = mlp(128, 150, 150, OBS + 4)
    disc = mlp(OBS, H, H, 4)
    vae_opt = adam(list(enc.parameters()) + list(mu_net.parameters()) + list(lv_net.parameters())
                   + list(dec.parameters()), lr=1e-2)
    disc_opt = adam(disc.parameters(), lr=1e-3)
    z = one_hot(4)
    zi = z.argmax(1)
    x = torch.cat([s, z], 1)

    def smm():
        h = enc(x)
        mu, lv = mu_net(h), lv_net(h)
        code = torch.randn_like(mu) * (0.5 * lv).exp() + mu
        sq = (x - dec(code)).square()
        kl = -0.5 * (1 + lv - mu.square() - lv.exp()).sum(1).mean()
        ce = F.cross_entropy(disc(s), zi, reduction="none")
        loss = 0.5 * kl + sq.mean() + ce.mean()
        vae_opt.zero_grad(set_to_none=True)
        disc_opt.zero_grad(set_to_none=True)
        loss.backward()
        vae_opt.step()
        disc_opt.step()
        return sq.sum(1, keepdim=True).detach() + math.log(4) + ce.detach()[:, None]

    timer.time("smm_update_reward", smm)

timer.report(torch)
