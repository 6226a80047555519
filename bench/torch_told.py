"""PyTorch reference of midl-models' TOLD bench (``crates/midl-models/benches/told.rs``), same case
names.

TD-MPC's TOLD model (reference: TD-MPC's ``tdmpc.py``) at MIDL's sizes (paper Table 9):
observations 24, actions 6, latent 50, encoder ``24 -> 256 -> 50``, every other MLP two hidden
layers of 1024 with ELU, Q functions ``[z, a] -> 1024 (LayerNorm, Tanh) -> 1024 (ELU) -> 1``,
policy ending in tanh; orthogonal weights, zero biases, zero last layers of the reward, the Qs
and the gate. Batch 512 sequences, horizon 5, float32.

- ``told_update``: one TD-MPC update with one dynamics MLP:
  1. without gradient, the targets: the target encoder on all ``6 x 512`` observations (the
     consistency targets), and ``y = r + 0.99 min(Q1-, Q2-)(h(s'), pi(h(s'), 0.05))`` on all
     ``5 x 512`` next observations at once;
  2. the model step: ``z0 = h(s0)``, then five steps of ``Q1, Q2, R`` and ``z' = d(z, a)`` on
     512 rows with gradient; per sequence ``2 clamp(sum_t 0.5^t cons_t) + 0.5 clamp(sum_t 0.5^t
     (R - r)^2) + 0.1 clamp(sum_t 0.5^t [(Q1 - y)^2 + (Q2 - y)^2])`` (clamps at 1e4), the batch
     mean over the horizon, one backward pass, the gradient norm clipped to 10, Adam (lr 1e-3)
     over every parameter but the policy's; the priorities ``sum_t 0.5^t (|Q1 - y| + |Q2 - y|)``;
  3. the policy step on the ``6 x 512`` detached latents of the rollout at once, the Qs frozen:
     ``-sum_t 0.5^t mean min(Q1, Q2)(z_t, pi(z_t, 0.05))``, clipped to 10, its own Adam;
  4. the target's EMA (tau 0.01) of the encoder and the Qs on every second update (paper
     Table 9).
  The policy's noise is ``clamp(0.05 eps, +-0.3)``, the action clamped into ``+-(1 - 1e-6)``
  with a straight-through gradient.
- ``ensemble_update``: the same with 4 latent dynamics members and the gate ``[z, a] -> 256 ->
  4`` (softmax). Quarter ``k`` of the batch is skill ``k``'s, so member ``k`` rolls it out (128
  rows each; the members' weights are stacked, one batched product per layer). The gate learns
  from the real latent transitions ``(h-(s_t), a_t) -> h-(s_t+1)`` of all ``5 x 512`` rows,
  ``mean sum_k q(k|z, a) ||d_k(z, a) - z'||^2`` with the members' predictions computed without
  gradient, plus ``1e-4 mean sum_k logit^2``; it is added to the model loss before the one
  backward pass.
- ``mppi_plan``: one TD-MPC plan call from an observation, the encoding included, over the gated
  4-member mixture ``z' = sum_k q(k|z, a) d_k(z, a)``: 24 policy sequences rolled out once, then
  6 iterations of 488 Gaussian sequences (mean 0 and std 2 at the start, clamped to ``[-1,
  1]``) plus the 24, horizon 5, value ``sum_t 0.99^t R + 0.99^5 min(Q1, Q2)(z_5, pi(z_5))``,
  the 64 elites weighted by ``exp(0.5 (G - max G))``, momentum 0.1 on the mean, std clamped to
  ``[0.05, 2]``; the action is one elite's first action drawn by weight, plus the last std's
  noise.
- ``mppi_plan_single``: the same plan call over the single dynamics MLP of ``told_update``.
- ``mppi_plan_top1``, ``mppi_plan_top2``: ``mppi_plan`` with sparse gating: each row of a
  rollout step keeps its ``k`` members of largest gate logit (``torch.topk``), weighted by the
  softmax of those ``k`` logits (the gate's probabilities renormalised over them); each member
  runs on its own rows only (gathered by index, its prediction added back by ``index_add_``).
  The gate's last layer is drawn from N(0, 1) instead of zero, so that the rows spread over
  the members.

The batch is fixed and synthetic (standard normal observations and rewards, uniform actions in
``[-1, 1]``); sampling it is not timed. Adam is PyTorch's fused implementation, as in
``torch_core.py``.

    python bench/torch_told.py --threads 1
"""

import copy

import timing

CASES = [
    "told_update",
    "ensemble_update",
    "mppi_plan",
    "mppi_plan_single",
    "mppi_plan_top1",
    "mppi_plan_top2",
]

OBS, ACT, LATENT = 24, 6, 50
ENC_DIM, MLP_DIM, GATE_DIM = 256, 1024, 256
ZA = LATENT + ACT
BATCH, HORIZON, MEMBERS = 512, 5, 4

# TD-MPC's update (its cfgs/default.yaml; MIDL Table 9 where it differs).
LR = 1e-3
DISCOUNT = 0.99
RHO = 0.5
CONSISTENCY_COEF, REWARD_COEF, VALUE_COEF = 2.0, 0.5, 0.1
LOSS_CLAMP = 1e4
GRAD_CLIP = 10.0
TAU, TARGET_EVERY = 0.01, 2
MIN_STD, NOISE_CLIP, ACTION_EPS = 0.05, 0.3, 1e-6
GATE_COEF, GATE_LOGIT_PENALTY = 1.0, 1e-4

# TD-MPC's planner; 488 Gaussian plus 24 policy sequences make 512 rows.
ITERATIONS = 6
GAUSSIAN, PI_TRAJS = 488, 24
ELITES = 64
TEMPERATURE, MOMENTUM = 0.5, 0.1
MAX_STD = 2.0

args = timing.parse(__doc__.splitlines()[0], CASES)
torch = timing.import_torch(args.threads)
nn = torch.nn
F = torch.nn.functional


def linear(fan_in, fan_out, zero=False):
    layer = nn.Linear(fan_in, fan_out)
    if zero:
        nn.init.zeros_(layer.weight)
    else:
        nn.init.orthogonal_(layer.weight)
    nn.init.zeros_(layer.bias)
    return layer


def mlp(fan_in, fan_out, hidden=MLP_DIM, zero_last=False):
    return nn.Sequential(
        linear(fan_in, hidden),
        nn.ELU(),
        linear(hidden, hidden),
        nn.ELU(),
        linear(hidden, fan_out, zero=zero_last),
    )


def q_net():
    return nn.Sequential(
        linear(ZA, MLP_DIM),
        nn.LayerNorm(MLP_DIM),
        nn.Tanh(),
        linear(MLP_DIM, MLP_DIM),
        nn.ELU(),
        linear(MLP_DIM, 1, zero=True),
    )


class Members(nn.Module):
    """``k`` dynamics MLPs ``ZA -> MLP_DIM -> MLP_DIM -> LATENT`` with their weights stacked
    ``(k, in, out)``, so that each layer of all members is one batched product."""

    def __init__(self, k):
        super().__init__()
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in [(ZA, MLP_DIM), (MLP_DIM, MLP_DIM), (MLP_DIM, LATENT)]:
            w = torch.empty(k, fan_out, fan_in)
            for member in w:
                nn.init.orthogonal_(member)
            self.weights.append(nn.Parameter(w.transpose(1, 2).contiguous()))
            self.biases.append(nn.Parameter(torch.zeros(k, 1, fan_out)))

    def member(self, m, x):
        """Member ``m`` alone: x: (rows, ZA) -> (rows, LATENT)."""
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            x = torch.addmm(b[m], x, w[m])
            if i < last:
                x = F.elu(x)
        return x

    def forward(self, x):
        """x: (k, rows, ZA) -> (k, rows, LATENT)."""
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            x = torch.baddbmm(b, x, w)
            if i < last:
                x = F.elu(x)
        return x


class Told(nn.Module):
    def __init__(self, members, top_k=None):
        super().__init__()
        self.members = members
        self.top_k = top_k
        self.encoder = nn.Sequential(linear(OBS, ENC_DIM), nn.ELU(), linear(ENC_DIM, LATENT))
        if members == 1:
            self.dynamics = mlp(ZA, LATENT)
        else:
            self.dynamics = Members(members)
            self.gate = nn.Sequential(
                linear(ZA, GATE_DIM), nn.ELU(), linear(GATE_DIM, members, zero=True)
            )
        self.reward = mlp(ZA, 1, zero_last=True)
        self.pi = mlp(LATENT, ACT)
        self.q1, self.q2 = q_net(), q_net()
        # The target network: the parts the losses read.
        online = {"encoder": self.encoder, "q1": self.q1, "q2": self.q2}
        self.target = copy.deepcopy(nn.ModuleDict(online)).requires_grad_(False)
        pi_ids = {id(p) for p in self.pi.parameters()}
        self.model_params = [
            p for p in self.parameters() if p.requires_grad and id(p) not in pi_ids
        ]
        self.pi_params = list(self.pi.parameters())
        self.q_params = list(self.q1.parameters()) + list(self.q2.parameters())
        self.optim = torch.optim.Adam(self.model_params, lr=LR, fused=True)
        self.pi_optim = torch.optim.Adam(self.pi_params, lr=LR, fused=True)
        self.ema_online = [p for m in online.values() for p in m.parameters()]
        self.ema_target = list(self.target.parameters())
        self.updates = 0

    def pi_sample(self, z, std):
        """``pi(z, std)``: the policy's mean plus ``clamp(std eps, +-NOISE_CLIP)``, clamped into
        ``+-(1 - ACTION_EPS)`` with a straight-through gradient (TD-MPC's truncated normal)."""
        mu = torch.tanh(self.pi(z))
        if std == 0:
            return mu
        a = mu + (torch.randn_like(mu) * std).clamp(-NOISE_CLIP, NOISE_CLIP)
        clamped = a.detach().clamp(-1 + ACTION_EPS, 1 - ACTION_EPS)
        return a - a.detach() + clamped

    def next(self, za):
        """The planning model's next latent: the one MLP, or the gate-weighted mean of the
        members' predictions."""
        if self.members == 1:
            return self.dynamics(za)
        if self.top_k is not None:
            return self.next_sparse(za)
        q = F.softmax(self.gate(za), dim=-1)
        preds = self.dynamics(za.expand(self.members, *za.shape))
        return torch.einsum("nk,knl->nl", q, preds)

    def next_sparse(self, za):
        """Each row's mean over its ``top_k`` members of largest gate logit, weighted by the
        softmax of those logits; each member on its own rows."""
        logits, picked = torch.topk(self.gate(za), self.top_k, dim=-1)
        w = F.softmax(logits, dim=-1)
        out = torch.zeros(za.shape[0], LATENT)
        for m in range(self.members):
            rows, slot = (picked == m).nonzero(as_tuple=True)
            if rows.numel() > 0:
                y = self.dynamics.member(m, za[rows])
                out.index_add_(0, rows, w[rows, slot].unsqueeze(1) * y)
        return out

    def update(self, obs, actions, rewards):
        """obs: ((H+1) B, OBS), actions: (H B, ACT), rewards: (H B, 1); row ``t B + i`` is step
        ``t`` of sequence ``i``."""
        b, h, k = BATCH, HORIZON, self.members
        hb = h * b
        with torch.no_grad():
            z_target = self.target["encoder"](obs)
            z_next = self.encoder(obs[b:])
            za_next = torch.cat([z_next, self.pi_sample(z_next, MIN_STD)], dim=1)
            td = rewards + DISCOUNT * torch.min(
                self.target["q1"](za_next), self.target["q2"](za_next)
            )
            if k > 1:
                za_real = torch.cat([z_target[:hb], actions], dim=1)
                preds = self.dynamics(za_real.expand(k, hb, ZA))
                err = (preds - z_target[b:]).square().sum(-1).T
        gate_loss = 0.0
        if k > 1:
            logits = self.gate(za_real)
            q = F.softmax(logits, dim=-1)
            gate_loss = (q * err).sum(1).mean() + GATE_LOGIT_PENALTY * logits.square().sum(1).mean()

        z = self.encoder(obs[:b])
        zs = [z.detach()]
        cons = rew = val = priorities = 0.0
        for t in range(h):
            rows = slice(t * b, (t + 1) * b)
            za = torch.cat([z, actions[rows]], dim=1)
            q1, q2 = self.q1(za), self.q2(za)
            r_hat = self.reward(za)
            target = z_target[(t + 1) * b : (t + 2) * b]
            if k == 1:
                z = self.dynamics(za)
                c = (z - target).square().mean(1, keepdim=True)
            else:
                f = self.dynamics(za.view(k, b // k, ZA))
                c = (f - target.view(k, b // k, LATENT)).square().mean(-1).reshape(b, 1)
                z = f.reshape(b, LATENT)
            zs.append(z.detach())
            rho, y = RHO**t, td[rows]
            cons = cons + rho * c
            rew = rew + rho * (r_hat - rewards[rows]).square()
            val = val + rho * ((q1 - y).square() + (q2 - y).square())
            priorities = priorities + rho * ((q1.detach() - y).abs() + (q2.detach() - y).abs())
        per_sequence = (
            CONSISTENCY_COEF * cons.clamp(max=LOSS_CLAMP)
            + REWARD_COEF * rew.clamp(max=LOSS_CLAMP)
            + VALUE_COEF * val.clamp(max=LOSS_CLAMP)
        )
        loss = per_sequence.mean() / h + GATE_COEF * gate_loss
        self.optim.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(self.model_params, GRAD_CLIP)
        self.optim.step()

        zs = torch.cat(zs, dim=0)
        for p in self.q_params:
            p.requires_grad_(False)
        za = torch.cat([zs, self.pi_sample(zs, MIN_STD)], dim=1)
        q_min = torch.min(self.q1(za), self.q2(za))
        rho_w = (RHO ** torch.arange(h + 1, dtype=torch.float32) / b).repeat_interleave(b)
        pi_loss = -(q_min.squeeze(1) * rho_w).sum()
        self.pi_optim.zero_grad()
        pi_loss.backward()
        nn.utils.clip_grad_norm_(self.pi_params, GRAD_CLIP)
        self.pi_optim.step()
        for p in self.q_params:
            p.requires_grad_(True)

        if self.updates % TARGET_EVERY == 0:
            with torch.no_grad():
                torch._foreach_lerp_(self.ema_target, self.ema_online, TAU)
        self.updates += 1
        return loss.item(), priorities

    @torch.inference_mode()
    def plan(self, obs):
        """One plan call from ``obs`` (1, OBS) at the first step of an episode; returns the
        action (ACT,)."""
        z0 = self.encoder(obs)
        z = z0.expand(PI_TRAJS, LATENT)
        pi_actions = torch.empty(HORIZON, PI_TRAJS, ACT)
        for t in range(HORIZON):
            pi_actions[t] = self.pi_sample(z, MIN_STD)
            if t + 1 < HORIZON:
                z = self.next(torch.cat([z, pi_actions[t]], dim=1))

        rows = GAUSSIAN + PI_TRAJS
        z0 = z0.expand(rows, LATENT)
        mean = torch.zeros(HORIZON, ACT)
        std = torch.full((HORIZON, ACT), MAX_STD)
        actions = torch.empty(HORIZON, rows, ACT)
        actions[:, GAUSSIAN:] = pi_actions
        for _ in range(ITERATIONS):
            noise = torch.randn(HORIZON, GAUSSIAN, ACT)
            actions[:, :GAUSSIAN] = (mean.unsqueeze(1) + std.unsqueeze(1) * noise).clamp(-1, 1)
            value = torch.nan_to_num(self.value(z0, actions), nan=0.0)
            elite_values, elite_rows = torch.topk(value, ELITES)
            elite_actions = actions[:, elite_rows]
            score = torch.exp(TEMPERATURE * (elite_values - elite_values.max()))
            score = score / score.sum()
            w = score.view(1, ELITES, 1)
            new_mean = (w * elite_actions).sum(1)
            new_std = (w * (elite_actions - new_mean.unsqueeze(1)).square()).sum(1).sqrt()
            mean = MOMENTUM * mean + (1 - MOMENTUM) * new_mean
            std = new_std.clamp(MIN_STD, MAX_STD)
        chosen = torch.multinomial(score, 1).item()
        return elite_actions[0, chosen] + std[0] * torch.randn(ACT)

    def value(self, z, actions):
        """``sum_t 0.99^t R(z_t, a_t) + 0.99^H min(Q1, Q2)(z_H, pi(z_H))`` for every row."""
        g, discount = 0.0, 1.0
        for t in range(HORIZON):
            za = torch.cat([z, actions[t]], dim=1)
            g = g + discount * self.reward(za)
            z = self.next(za)
            discount *= DISCOUNT
        za = torch.cat([z, self.pi_sample(z, 0)], dim=1)
        g = g + discount * torch.min(self.q1(za), self.q2(za))
        return g.squeeze(1)


def synthetic_batch():
    obs = torch.randn((HORIZON + 1) * BATCH, OBS)
    actions = torch.empty(HORIZON * BATCH, ACT).uniform_(-1, 1)
    rewards = torch.randn(HORIZON * BATCH, 1)
    return obs, actions, rewards


timer = timing.Timer(args.threads, args.quick, warmup_s=3.0, measure_s=15.0, min_samples=10)

for case, members in [("told_update", 1), ("ensemble_update", MEMBERS)]:
    if case in args.only:
        model = Told(members)
        batch = synthetic_batch()
        timer.time(case, lambda model=model, batch=batch: model.update(*batch))

for case, members, top_k in [
    ("mppi_plan", MEMBERS, None),
    ("mppi_plan_single", 1, None),
    ("mppi_plan_top1", MEMBERS, 1),
    ("mppi_plan_top2", MEMBERS, 2),
]:
    if case in args.only:
        model = Told(members, top_k)
        if top_k is not None:
            nn.init.normal_(model.gate[2].weight)
        obs = torch.randn(1, OBS)
        timer.time(case, lambda model=model, obs=obs: model.plan(obs))

timer.report(torch)
