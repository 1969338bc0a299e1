"""The paper's two Q-networks. Both take the replay's raw dtype and scale inside, so the
replay and the acting path never hold float copies of observations."""

from __future__ import annotations

import torch
from torch import nn


def fp32_head(body: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
    """``body(x)`` with its last layer, the Q-value head, outside any autocast: bf16's 8-bit
    mantissa would round Q-values near 100 to steps of 0.5, coarser than the gaps between
    actions that greedy acting and the TD error depend on. Plain ``body(x)`` in fp32."""
    *features, head = body  # unpacking, not slicing: a slice builds a new module (56 us)
    for layer in features:
        x = layer(x)
    if not torch.is_autocast_enabled(x.device.type):
        return head(x)
    with torch.autocast(x.device.type, enabled=False):
        return head(x.float())


class NoisyLinear(nn.Module):
    """Fortunato et al. (2018), factorised Gaussian noise: w = mu_w + sigma_w * f(e_out) f(e_in)^T,
    b = mu_b + sigma_b * f(e_out), f(x) = sign(x) sqrt(|x|). Fresh noise at every forward in
    training mode (acting and each update), drawn from torch's RNG, which every checkpoint
    holds; in eval mode the mean weights alone (the evaluation protocol's noise-free greedy)."""

    def __init__(self, in_features: int, out_features: int, sigma0: float = 0.5) -> None:
        super().__init__()
        self.in_features, self.out_features = in_features, out_features
        bound = in_features**-0.5
        self.weight_mu = nn.Parameter(torch.empty(out_features, in_features).uniform_(-bound, bound))
        self.bias_mu = nn.Parameter(torch.empty(out_features).uniform_(-bound, bound))
        self.weight_sigma = nn.Parameter(torch.full((out_features, in_features), sigma0 * bound))
        self.bias_sigma = nn.Parameter(torch.full((out_features,), sigma0 * bound))

    @staticmethod
    def _f(x: torch.Tensor) -> torch.Tensor:
        return x.sign() * x.abs().sqrt()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training:
            return nn.functional.linear(x, self.weight_mu, self.bias_mu)
        dev = self.weight_mu.device
        e_in = self._f(torch.randn(self.in_features, device=dev))
        e_out = self._f(torch.randn(self.out_features, device=dev))
        # x (mu_w + sigma_w * e_out e_in^T)^T = x mu_w^T + ((x * e_in) sigma_w^T) * e_out: the
        # same sum without building the noisy weight, 3.8x faster for one observation and 11%
        # for a batch of 32 with its backward on the 3136x512 layer (fp32, AMX Xeon). The noise
        # takes x's dtype, so under bf16 autocast the layer stays bf16 as a plain linear does.
        bias = self.bias_mu + self.bias_sigma * e_out
        mean = nn.functional.linear(x, self.weight_mu, bias)
        e_in, e_out = e_in.to(x.dtype), e_out.to(x.dtype)
        return mean + nn.functional.linear(x * e_in, self.weight_sigma) * e_out


def linear(in_features: int, out_features: int, noisy: bool) -> nn.Module:
    return NoisyLinear(in_features, out_features) if noisy else nn.Linear(in_features, out_features)


class DuelingHead(nn.Module):
    """Wang et al. (2016): Q(s, a) = V(s) + A(s, a) - mean_a' A(s, a'). The mean (not the max)
    makes V and A identifiable and, as the paper found, learns more stably."""

    def __init__(self, in_features: int, num_actions: int, noisy: bool = False) -> None:
        super().__init__()
        self.value = linear(in_features, 1, noisy)
        self.advantage = linear(in_features, num_actions, noisy)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        advantage = self.advantage(x)
        return self.value(x) + advantage - advantage.mean(dim=1, keepdim=True)


def q_head(in_features: int, num_actions: int, dueling: bool, noisy: bool = False) -> nn.Module:
    if dueling:
        return DuelingHead(in_features, num_actions, noisy)
    return linear(in_features, num_actions, noisy)


class NatureCNN(nn.Module):
    """Mnih et al. (2015) / the paper: 3 convs, dense 512, one output per action."""

    def __init__(
        self, in_channels: int, num_actions: int, dueling: bool = False, noisy: bool = False
    ) -> None:
        super().__init__()
        self.body = nn.Sequential(
            nn.Conv2d(in_channels, 32, 8, stride=4),
            nn.ReLU(),
            nn.Conv2d(32, 64, 4, stride=2),
            nn.ReLU(),
            nn.Conv2d(64, 64, 3, stride=1),
            nn.ReLU(),
            nn.Flatten(),
            linear(64 * 7 * 7, 512, noisy),  # noisy nets: the dense layers (Fortunato et al.)
            nn.ReLU(),
            q_head(512, num_actions, dueling, noisy),
        )

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return fp32_head(self.body, obs.float() / 255.0)


class Mlp(nn.Module):
    """ReLU MLP. With ``unpack_bits`` a (B, n) uint8 input becomes (B, 8n) bits first: the
    paper's RAM agent sees the 128 RAM bytes as 1024 bits."""

    def __init__(
        self,
        in_features: int,
        hidden_sizes: tuple[int, ...],
        num_actions: int,
        unpack_bits: bool,
        dueling: bool = False,
        noisy: bool = False,
    ) -> None:
        super().__init__()
        self.unpack_bits = unpack_bits
        width = in_features * 8 if unpack_bits else in_features
        layers: list[nn.Module] = []
        for i, size in enumerate(hidden_sizes):  # noisy nets: the last hidden layer and the head
            layers += [linear(width, size, noisy and i == len(hidden_sizes) - 1), nn.ReLU()]
            width = size
        layers.append(q_head(width, num_actions, dueling, noisy))
        self.body = nn.Sequential(*layers)
        self.register_buffer("_shifts", torch.arange(7, -1, -1, dtype=torch.uint8), persistent=False)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        if self.unpack_bits:
            bits = (obs.unsqueeze(-1) >> self._shifts) & 1
            obs = bits.flatten(1)
        return fp32_head(self.body, obs.float())


def place(net: nn.Module, device: torch.device, precision: str = "fp32") -> nn.Module:
    """``net`` on ``device`` in the layout its convolutions run fastest in: channels-last on
    the CPU (oneDNN's native layout: 5% off an fp32 update, make bench) and for bf16 (AMX,
    tensor cores); NCHW for fp32 on CUDA. A no-op layout change for networks without convs."""
    fast = device.type == "cpu" or precision == "bf16"
    return net.to(device, memory_format=torch.channels_last if fast else torch.contiguous_format)


def build_q_network(
    observation: str,
    num_actions: int,
    obs_shape: tuple[int, ...],
    mlp_hidden_sizes: tuple[int, ...],
    dueling: bool = False,
    noisy: bool = False,
) -> nn.Module:
    """The paper's network for an observation kind: Nature CNN for images, MLP otherwise;
    ``dueling`` swaps the last layer for a dueling head, ``noisy`` the dense layers for noisy
    ones."""
    if observation == "image":
        return NatureCNN(obs_shape[0], num_actions, dueling, noisy)
    ram = observation == "ram"
    return Mlp(
        obs_shape[0], tuple(mlp_hidden_sizes), num_actions, unpack_bits=ram, dueling=dueling, noisy=noisy
    )
