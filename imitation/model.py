"""The learned policy: a torch MLP, and its export to the plain-array file that
controllers.policy evaluates inside the numba step (so rollouts never call torch)."""
import numpy as np
import torch
from torch import nn

from controllers.policy import PolicyArrays
from microsim import policy_file
from controllers.observations import input_dim


class MLP(nn.Module):
    """Linear -> ReLU -> Dropout for each hidden width, then a linear scalar output (the acceleration)."""

    def __init__(self, n_in, hidden=(32, 32, 32), dropout=0.5):
        super().__init__()
        layers, w = [], n_in
        for h in hidden:
            layers += [nn.Linear(w, h), nn.ReLU(), nn.Dropout(dropout)]
            w = h
        layers.append(nn.Linear(w, 1))
        self.net = nn.Sequential(*layers)
        self.sizes = [n_in, *hidden, 1]

    def forward(self, x):
        return self.net(x).squeeze(-1)

    def linears(self):
        return [m for m in self.net if isinstance(m, nn.Linear)]


def make_model(history, hidden, dropout, seed):
    """A freshly initialised MLP for observations with `history` past steps (deterministic in seed)."""
    gen_state = torch.random.get_rng_state()
    torch.manual_seed(seed)
    model = MLP(input_dim(history), tuple(hidden), dropout)
    torch.random.set_rng_state(gen_state)
    return model


def to_arrays(model):
    """(sizes, flat weights, flat biases) in controllers.policy's layout."""
    lin = model.linears()
    sizes = np.array([lin[0].in_features] + [m.out_features for m in lin], np.int64)
    w = np.concatenate([m.weight.detach().cpu().double().numpy().ravel() for m in lin])
    b = np.concatenate([m.bias.detach().cpu().double().numpy().ravel() for m in lin])
    return PolicyArrays(sizes, w, b)


def export(model, path, history, every_s, extra=None):
    """Write the versioned policy file (dropout is a training device and is not part of it)."""
    arr = to_arrays(model)
    policy_file.save(path, arr.sizes, arr.weights, arr.biases, history, every_s, extra)
    return arr
