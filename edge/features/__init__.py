"""The one TRR feature definition, in a batch form and a streaming form.

Definition (causal everywhere, so training sees what the device computes):

1. preprocessing: Butterworth band-pass 15–150 Hz and notches at 50, 100 and
   150 Hz (width 5 Hz), causal SOS;
2. band filters: Butterworth band-passes, by default (15, 40), (40, 80),
   (80, 150) Hz ("paper"), or one band (5, 150) Hz ("simplified");
3. per band and channel, z-score with the training mean and standard deviation;
4. per band, the OAS covariance of each ``window``-sample window (150 = 300 ms)
   ending every ``step`` samples (a multiple of which is the hop, 50 = 100 ms);
5. per band, the tangent vector at the band's reference matrix (the Riemannian
   mean of the training covariances); bands concatenated in band order
   (8 channels: 36 values per band, 108 for three bands);
6. sequences of ``seq_len`` (10) window vectors ``hop`` samples apart, oldest
   first, labelled with the newest window's last sample.

:func:`batch_features` computes every window of a whole recording;
:class:`StreamingFeatures` takes chunks of any size, carries filter state and
block sums, and produces each new window's vector with O(hop) work.
:func:`fit_state` learns the z-score and the references from training data.

The parts, each importing its siblings directly (this module only re-exports them, so
``from edge.features import X`` keeps working):

- :mod:`edge.features.spec`: :class:`FeatureSpec`, its design and the one step rule;
  the non-finite input check;
- :mod:`edge.features.state`: :class:`FeatureState` and its fitting;
- :mod:`edge.features.batch`: the batch form over a whole recording;
- :mod:`edge.features.sequences`: sequences of windows, batch and streaming;
- :mod:`edge.features.stream`: :class:`StreamingFeatures`, the streaming form;
- :mod:`edge.features.fused`: its fused steady-state step.
"""

from edge.features.batch import (
    band_covariances,
    batch_features,
    batched_covariances,
    covariances_to_features,
    filter_bands,
    rotate_covariances,
    window_ends,
)
from edge.features.sequences import SequenceBuffer, make_sequences
from edge.features.spec import (
    BAND_SETS,
    HOP_S,
    MIN_LIVE_STEP,
    PAPER_BANDS,
    SIMPLIFIED_BANDS,
    WINDOW_S,
    FeatureSpec,
    check_finite,
    first_nonfinite,
)
from edge.features.state import (
    MIN_LOG_DISTANCE_STD,
    FeatureState,
    fit_recentred,
    fit_state,
    fit_zscore,
    log_distance_stats,
    tangent_distances,
)
from edge.features.stream import Z_LIMIT, StreamingFeatures

__all__ = [
    "BAND_SETS", "HOP_S", "MIN_LIVE_STEP", "MIN_LOG_DISTANCE_STD", "PAPER_BANDS",
    "SIMPLIFIED_BANDS", "WINDOW_S", "Z_LIMIT", "FeatureSpec", "FeatureState", "SequenceBuffer",
    "StreamingFeatures", "band_covariances", "batch_features", "batched_covariances",
    "check_finite", "covariances_to_features", "filter_bands", "first_nonfinite",
    "fit_recentred", "fit_state", "fit_zscore", "log_distance_stats", "make_sequences",
    "rotate_covariances", "tangent_distances", "window_ends",
]
