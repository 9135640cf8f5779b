"""The TRR network and the baselines (PyTorch).

Every network takes a batch of sequences ``(batch, seq_len, n_features)`` and returns
standardised joint angles ``(batch, n_joints)``.  For TRR and the MLPs a step is one feature
window (``seq_len`` = 10 windows; the MLP baselines use only the newest), the input contract of
the device.  For the raw-EMG baselines (:class:`CRNNNet`, :class:`VEMG2PoseNet`) a step is one
EMG sample and ``n_features`` the channel count: ``seq_len`` is the spec's context (1.2 s,
600 samples at 500 Hz), the input of :mod:`edge.rawemg`, already z-scored there.

Every network stores its constructor arguments in ``hparams`` (JSON types) so that
:func:`build` rebuilds it from a saved run, and exports to ONNX (opset 17) with a dynamic
batch axis.
"""

import math

import torch
from torch import nn


class Standardise(nn.Module):
    """Fixed affine input scaling, ``(x - mean) / std`` (identity by default)."""

    def __init__(self, n_features):
        super().__init__()
        self.register_buffer("mean", torch.zeros(n_features))
        self.register_buffer("std", torch.ones(n_features))

    def forward(self, x):
        return (x - self.mean) / self.std


class TRRNet(nn.Module):
    """Temporal Riemannian Regressor: Dense(256, tanh) per step → GRU(256) → GRU(128)
    → Dense(64, tanh) → Dense(n_joints).  Dropout 0.1 on the inputs of both GRUs.

    Parameters
    ----------
    n_features : int
    n_joints : int
    sizes : (int, int, int, int)
        Dense, first GRU, second GRU and last hidden sizes.
    dropout : float
    """

    def __init__(self, n_features, n_joints=15, sizes=(256, 256, 128, 64), dropout=0.1):
        super().__init__()
        d1, g1, g2, d2 = sizes
        self.hparams = {"n_features": n_features, "n_joints": n_joints, "sizes": list(sizes),
                        "dropout": dropout}
        self.inputs = Standardise(n_features)
        self.dense_in = nn.Linear(n_features, d1)
        self.drop1 = nn.Dropout(dropout)
        self.gru1 = nn.GRU(d1, g1, batch_first=True)
        self.drop2 = nn.Dropout(dropout)
        self.gru2 = nn.GRU(g1, g2, batch_first=True)
        self.dense_mid = nn.Linear(g2, d2)
        self.out = nn.Linear(d2, n_joints)

    def forward(self, x):
        h = torch.tanh(self.dense_in(self.inputs(x)))
        h, _ = self.gru1(self.drop1(h))
        h, _ = self.gru2(self.drop2(h))
        return self.out(torch.tanh(self.dense_mid(h[:, -1])))


class MLPNet(nn.Module):
    """MLP baseline on the newest window: four tanh layers (256, 256, 128, 64)."""

    def __init__(self, n_features, n_joints=15, sizes=(256, 256, 128, 64)):
        super().__init__()
        self.hparams = {"n_features": n_features, "n_joints": n_joints, "sizes": list(sizes)}
        self.inputs = Standardise(n_features)
        layers, prev = [], n_features
        for s in sizes:
            layers += [nn.Linear(prev, s), nn.Tanh()]
            prev = s
        layers.append(nn.Linear(prev, n_joints))
        self.body = nn.Sequential(*layers)

    def forward(self, x):
        return self.body(self.inputs(x[:, -1]))


def _conv_len(n, kernel, stride=1):
    """Output length of an unpadded convolution (or pooling) over ``n`` steps."""
    return (n - kernel) // stride + 1


class CRNNNet(nn.Module):
    """The paper's CRNN on raw EMG samples (or their envelope).

    Five Conv1d along time (32 filters, kernel 3, no padding, ReLU), MaxPool(2) after each of
    the first four; BatchNorm; the conv output cut into windows of ``window`` (20) steps every
    ``step`` (6); a time-distributed Dense(128, ReLU) on each flattened window (time-major);
    GRU(128) -> GRU(64) over the windows; Dense(64, tanh); Dense(n_joints).  The paper trains it
    with Adam, Huber loss, lr 2e-4, batch 512 (``export.train.ARCH_DEFAULTS``).

    The windows are aligned to the newest conv step: the last window ends at the last step and
    the others start ``step`` earlier each, so the activity just before the target sample is
    always seen; the oldest steps that do not fill a window are left out.  When the conv output
    is shorter than ``window`` (a context below 382 samples, e.g. 1.2 s at 250 Hz), it
    is zero-padded at its old end to one window.  The window positions are fixed by
    ``seq_len`` at construction: a constant gather (and, when padded, a constant mask) in the
    exported graph.

    Parameters
    ----------
    n_features : int
        EMG channels.
    n_joints : int
    seq_len : int
        Samples per sequence (the spec's context).
    filters, kernel, n_conv, n_pool : int
    window, step : int
        Segmentation of the conv output, in conv steps.
    dense : int
    grus : (int, int)
    hidden : int
    """

    def __init__(self, n_features, n_joints=15, seq_len=600, filters=32, kernel=3, n_conv=5,
                 n_pool=4, window=20, step=6, dense=128, grus=(128, 64), hidden=64):
        super().__init__()
        self.hparams = {"n_features": n_features, "n_joints": n_joints, "seq_len": seq_len,
                        "filters": filters, "kernel": kernel, "n_conv": n_conv,
                        "n_pool": n_pool, "window": window, "step": step, "dense": dense,
                        "grus": list(grus), "hidden": hidden}
        layers, prev, n = [], n_features, seq_len
        for i in range(n_conv):
            layers += [nn.Conv1d(prev, filters, kernel), nn.ReLU()]
            n = _conv_len(n, kernel)
            if i < n_pool:
                layers.append(nn.MaxPool1d(2))
                n = _conv_len(n, 2, 2)
            prev = filters
        if n < 1:
            raise ValueError(f"seq_len {seq_len} is too short for {n_conv} convolutions and "
                             f"{n_pool} poolings")
        self.convs = nn.Sequential(*layers)
        self.norm = nn.BatchNorm1d(filters)
        self.conv_len = n
        n_windows = max(1, (n - window) // step + 1)
        starts = n - window - step * torch.arange(n_windows - 1, -1, -1)
        pos = (starts[:, None] + torch.arange(window)).reshape(-1)
        self.padded = bool((pos < 0).any())  # conv output shorter than one window
        self.n_windows, self.window_size = n_windows, window * filters
        # conv steps of the windows, in order; a padding position takes step 0 times 0
        self.register_buffer("index", pos.clamp(min=0), persistent=False)
        self.register_buffer("keep", (pos >= 0).float()[:, None], persistent=False)
        self.dense_in = nn.Linear(window * filters, dense)
        self.gru1 = nn.GRU(dense, grus[0], batch_first=True)
        self.gru2 = nn.GRU(grus[0], grus[1], batch_first=True)
        self.dense_mid = nn.Linear(grus[1], hidden)
        self.out = nn.Linear(hidden, n_joints)

    def forward(self, x):
        h = self.norm(self.convs(x.transpose(1, 2)))  # (batch, filters, conv_len)
        h = h.transpose(1, 2)[:, self.index]  # (batch, n_windows * window, filters)
        if self.padded:
            h = h * self.keep
        h = torch.relu(self.dense_in(h.reshape(-1, self.n_windows, self.window_size)))
        h, _ = self.gru1(h)
        h, _ = self.gru2(h)
        return self.out(torch.tanh(self.dense_mid(h[:, -1])))


def split_stride(total):
    """Two strides whose product is ``total``: the smallest divisor >= sqrt(total), the rest."""
    first = next(d for d in range(math.isqrt(total), total + 1)
                 if d * d >= total and total % d == 0)
    return first, total // first


class _ConvBlock(nn.Module):
    """Strided Conv1d over time, then layer norm over the channels, then ReLU."""

    def __init__(self, n_in, n_out, kernel, stride):
        super().__init__()
        self.conv = nn.Conv1d(n_in, n_out, kernel, stride)
        self.norm = nn.LayerNorm(n_out)

    def forward(self, x):  # (batch, channels, time)
        h = self.norm(self.conv(x).transpose(1, 2)).transpose(1, 2)
        return torch.relu(h)


class _TDSConv(nn.Module):
    """Time-depth-separable convolution: the features are ``n_groups`` groups of ``channels``;
    a conv over ``kernel`` time steps mixes the channels within each group (the same weights
    for every group), then ReLU, residual, layer norm.  No padding: ``n_in`` steps in,
    ``n_in - kernel + 1`` out."""

    def __init__(self, channels, n_groups, kernel, n_in):
        super().__init__()
        self.channels, self.n_groups, self.kernel = channels, n_groups, kernel
        self.n_in, self.n_out = n_in, n_in - kernel + 1
        self.conv = nn.Conv2d(channels, channels, (kernel, 1))
        self.norm = nn.LayerNorm(channels * n_groups)

    def forward(self, x):  # (batch, time, channels * n_groups), channel-major
        h = x.reshape(-1, self.n_in, self.channels, self.n_groups).permute(0, 2, 1, 3)
        h = torch.relu(self.conv(h)).permute(0, 2, 1, 3)  # (batch, n_out, channels, n_groups)
        h = h.reshape(-1, self.n_out, self.channels * self.n_groups)
        return self.norm(h + x[:, self.kernel - 1 :])


class _TDSFullyConnected(nn.Module):
    """Two linear layers with a ReLU between, residual, layer norm."""

    def __init__(self, n):
        super().__init__()
        self.fc = nn.Sequential(nn.Linear(n, n), nn.ReLU(), nn.Linear(n, n))
        self.norm = nn.LayerNorm(n)

    def forward(self, x):
        return self.norm(x + self.fc(x))


class VEMG2PoseNet(nn.Module):
    """A vemg2pose-style network: a TDS convolutional encoder and a 2-layer LSTM(512) decoder.

    Written from the published description (Meta's code is not reused).  Encoder: two strided
    conv blocks (Conv1d, layer norm, ReLU; kernel twice the stride) whose strides multiply to
    ``round(fs / 25)`` (80 = 10 x 8 at 2 kHz, 20 = 5 x 4 at 500 Hz), so the features come at
    25 Hz at any rate; then ``n_blocks`` time-depth-separable blocks, each a conv over time
    (``kernel`` steps, no padding) within ``width / groups``-feature channel groups and a fully
    connected block, both residual with layer norm.  Decoder: LSTM(512) x 2 over the feature
    steps; Dense(n_joints) on the last step.  About 5 M parameters at 2 kHz x 16 channels
    (4.7 M at 500 Hz x 8); the paper trains it with batch 64 and lr 1e-3
    (``export.train.ARCH_DEFAULTS``).

    Differences from Meta's vemg2pose:

    - context: a fixed 1.2 s window (the spec's context, the same as every model here: 600
      samples at 500 Hz, 2400 at 2 kHz), not long windows with a 1,790-sample left context;
      the encoder leaves 12 steps (0.48 s) to the decoder at either rate;
    - output: the angles at the newest step directly; no velocity integration (Meta's decoder
      predicts joint velocities integrated from a known start pose, which a fixed sliding
      window does not have), trained on standardised angles with the Huber loss like every
      model here;
    - rate: the decoder runs at the 25 Hz feature rate (Meta's upsamples to 50 Hz), and our
      500 Hz recordings are not resampled to 2 kHz (the paper interpolated them): the stride
      scales with the rate instead;
    - sizes: widths 256, 4 TDS blocks of kernel 5, LSTM 2 x 512, about 5 M parameters against
      Meta's about 6 M; the exact layer sizes of Meta's encoder are not reproduced;
    - the input is the z-scored causally preprocessed EMG of :mod:`edge.rawemg`.

    Parameters
    ----------
    n_features : int
        EMG channels.
    n_joints : int
    seq_len : int
        Samples per sequence (the spec's context).
    fs : float
        Sampling rate (sets the total stride).
    width, groups, n_blocks, kernel : int
        Encoder feature width, TDS channel groups, TDS blocks, TDS conv kernel (feature steps).
    hidden, layers : int
        LSTM size and depth.
    feature_hz : float
        Feature rate of the encoder.
    """

    def __init__(self, n_features, n_joints=15, seq_len=600, fs=500.0, width=256, groups=16,
                 n_blocks=4, kernel=5, hidden=512, layers=2, feature_hz=25.0):
        super().__init__()
        self.hparams = {"n_features": n_features, "n_joints": n_joints, "seq_len": seq_len,
                        "fs": float(fs), "width": width, "groups": groups,
                        "n_blocks": n_blocks, "kernel": kernel, "hidden": hidden,
                        "layers": layers, "feature_hz": float(feature_hz)}
        total = round(fs / feature_hz)
        if total < 1:
            raise ValueError(f"sampling rate {fs} Hz is below the feature rate {feature_hz} Hz")
        if width % groups:
            raise ValueError(f"width {width} must be a multiple of groups {groups}")
        self.strides = split_stride(total)
        blocks, prev, n = [], n_features, seq_len
        for s in self.strides:
            blocks.append(_ConvBlock(prev, width, 2 * s, s))
            n = _conv_len(n, 2 * s, s)
            prev = width
        self.front = nn.Sequential(*blocks)
        tds = []
        for _ in range(n_blocks):
            tds += [_TDSConv(width // groups, groups, kernel, n),
                    _TDSFullyConnected(width)]
            n -= kernel - 1
        if n < 1:
            raise ValueError(f"seq_len {seq_len} at {fs} Hz leaves no feature step after the "
                             f"encoder; it needs at least {n_blocks * (kernel - 1) + 1} steps "
                             f"of {1000.0 / feature_hz:g} ms")
        self.tds = nn.Sequential(*tds)
        self.n_steps = n  # feature steps the decoder sees
        self.lstm = nn.LSTM(width, hidden, num_layers=layers, batch_first=True)
        self.out = nn.Linear(hidden, n_joints)

    def forward(self, x):
        h = self.front(x.transpose(1, 2)).transpose(1, 2)  # (batch, steps, width)
        h, _ = self.lstm(self.tds(h))
        return self.out(h[:, -1])


class Degrees(nn.Module):
    """A trained network with the target de-standardisation folded in (output in degrees)."""

    def __init__(self, net, y_mean, y_std):
        super().__init__()
        self.net = net
        self.register_buffer("y_mean", torch.as_tensor(y_mean, dtype=torch.float32))
        self.register_buffer("y_std", torch.as_tensor(y_std, dtype=torch.float32))

    def forward(self, features):
        return self.net(features) * self.y_std + self.y_mean


ARCHITECTURES = {"trr": TRRNet, "mlp": MLPNet, "crnn": CRNNNet, "vemg2pose": VEMG2PoseNet}


def build(arch, hparams):
    """Rebuild a network from its architecture name and hyper-parameters."""
    if arch not in ARCHITECTURES:
        raise ValueError(f"unknown architecture {arch!r}; known: {sorted(ARCHITECTURES)}")
    # JSON turned the tuples into lists
    hp = {k: tuple(v) if isinstance(v, list) else v for k, v in hparams.items()}
    return ARCHITECTURES[arch](**hp)


def n_parameters(net):
    return sum(p.numel() for p in net.parameters())
