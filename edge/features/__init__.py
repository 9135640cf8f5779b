"""The one TRR feature definition (see :mod:`edge.features.stream`)."""

from edge.features.stream import (
    BAND_SETS,
    HOP_S,
    MIN_LOG_DISTANCE_STD,
    PAPER_BANDS,
    SIMPLIFIED_BANDS,
    WINDOW_S,
    Z_LIMIT,
    FeatureSpec,
    FeatureState,
    SequenceBuffer,
    StreamingFeatures,
    band_covariances,
    batch_features,
    check_finite,
    covariances_to_features,
    filter_bands,
    first_nonfinite,
    fit_recentred,
    fit_state,
    fit_zscore,
    log_distance_stats,
    make_sequences,
    rotate_covariances,
    tangent_distances,
    window_ends,
)

__all__ = [
    "BAND_SETS", "HOP_S", "MIN_LOG_DISTANCE_STD", "PAPER_BANDS", "SIMPLIFIED_BANDS",
    "WINDOW_S", "Z_LIMIT", "FeatureSpec", "FeatureState", "SequenceBuffer",
    "StreamingFeatures", "band_covariances", "batch_features", "check_finite",
    "covariances_to_features", "filter_bands", "first_nonfinite", "fit_recentred", "fit_state",
    "fit_zscore", "log_distance_stats", "make_sequences", "rotate_covariances",
    "tangent_distances", "window_ends",
]
