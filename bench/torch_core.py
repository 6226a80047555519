"""PyTorch reference of midl-core's bench (``crates/midl-core/benches/core.rs``), same case names.

The dynamics MLP of TD-MPC at MIDL's sizes (paper Table 9): ``(50+6) -> 1024 -> 1024 -> 50`` with
ELU and PyTorch's default initialisation, in float32.

- ``mlp_step_b512``: one training step on 512 rows: forward, ``mse_loss`` against a fixed
  target, backward, Adam (lr 1e-3).
- ``ensemble4_step_b512``: four such MLPs, member ``k`` on rows ``128k .. 128k+127``, the loss
  the sum of the four mean squared errors, one Adam step over all of them. The members' weights
  are stacked, ``(4, in, out)``, so each layer is one batched product (``torch.baddbmm``).
- ``mlp_forward_b537``: the forward pass alone on a planning batch of 537 rows, under
  ``torch.inference_mode``.
- ``matmul_512x1056x1024``, ``matmul_512x1024x1024``: ``torch.mm(a, b, out=c)`` for
  ``(m, k) @ (k, n)``.

Adam is PyTorch's fused implementation (``fused=True``, one pass over each parameter's
values, gradients and moments), the fastest of its implementations on the CPU
(``docs/performance.md``). Inputs and targets are standard normal draws, made once; only the
calls are timed.

    python bench/torch_core.py --threads 1
"""

import math

import timing

CASES = [
    "mlp_step_b512",
    "ensemble4_step_b512",
    "mlp_forward_b537",
    "matmul_512x1056x1024",
    "matmul_512x1024x1024",
]
IN, HID, OUT = 56, 1024, 50
MEMBERS = 4

args = timing.parse(__doc__.splitlines()[0], CASES)
torch = timing.import_torch(args.threads)
nn = torch.nn
F = torch.nn.functional


def mlp():
    return nn.Sequential(
        nn.Linear(IN, HID), nn.ELU(), nn.Linear(HID, HID), nn.ELU(), nn.Linear(HID, OUT)
    )


class StackedMlp(nn.Module):
    """``MEMBERS`` MLPs of the shape of :func:`mlp`, weights stacked ``(members, in, out)``, each
    drawn as ``nn.Linear`` draws its own (uniform within ``±1/sqrt(in)``)."""

    def __init__(self):
        super().__init__()
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in [(IN, HID), (HID, HID), (HID, OUT)]:
            bound = 1.0 / math.sqrt(fan_in)
            w = torch.empty(MEMBERS, fan_in, fan_out).uniform_(-bound, bound)
            b = torch.empty(MEMBERS, 1, fan_out).uniform_(-bound, bound)
            self.weights.append(nn.Parameter(w))
            self.biases.append(nn.Parameter(b))

    def forward(self, x):
        """x: (members, rows, IN) -> (members, rows, OUT)."""
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            x = torch.baddbmm(b, x, w)
            if i < last:
                x = F.elu(x)
        return x


timer = timing.Timer(args.threads, args.quick, warmup_s=1.0, measure_s=4.0, min_samples=20)

if "mlp_step_b512" in args.only:
    net = mlp()
    opt = torch.optim.Adam(net.parameters(), lr=1e-3, fused=True)
    x, y = torch.randn(512, IN), torch.randn(512, OUT)

    def mlp_step():
        loss = F.mse_loss(net(x), y)
        opt.zero_grad()
        loss.backward()
        opt.step()

    timer.time("mlp_step_b512", mlp_step)

if "ensemble4_step_b512" in args.only:
    ens = StackedMlp()
    opt = torch.optim.Adam(ens.parameters(), lr=1e-3, fused=True)
    rows = 512 // MEMBERS
    x = torch.randn(512, IN).view(MEMBERS, rows, IN)
    y = torch.randn(512, OUT).view(MEMBERS, rows, OUT)

    def ensemble_step():
        # The sum over members of each member's mean squared error.
        loss = (ens(x) - y).square().mean(dim=(1, 2)).sum()
        opt.zero_grad()
        loss.backward()
        opt.step()

    timer.time("ensemble4_step_b512", ensemble_step)

if "mlp_forward_b537" in args.only:
    net = mlp()
    x = torch.randn(537, IN)

    def forward():
        with torch.inference_mode():
            return net(x)

    timer.time("mlp_forward_b537", forward)

for m, k, n in [(512, 1056, 1024), (512, 1024, 1024)]:
    case = f"matmul_{m}x{k}x{n}"
    if case in args.only:
        a, b, c = torch.randn(m, k), torch.randn(k, n), torch.empty(m, n)
        timer.time(case, lambda a=a, b=b, c=c: torch.mm(a, b, out=c))

timer.report(torch)
