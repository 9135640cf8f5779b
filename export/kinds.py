"""The model kinds ``train`` and ``evaluate`` know: network and input of each (no torch here,
so the command line can list them without importing it)."""

MODEL_KINDS = {
    "trr": {"arch": "trr", "features": "cmts", "bands": "paper"},
    "trr-simplified": {"arch": "trr", "features": "cmts", "bands": "simplified"},
    "mlp-cmts": {"arch": "mlp", "features": "cmts", "bands": "paper"},
    "mlp-tdf": {"arch": "mlp", "features": "tdf", "bands": "paper"},
    # workstation baselines on raw EMG windows (edge/rawemg.py); "bands" only picks the spec
    "crnn-raw": {"arch": "crnn", "features": "raw", "bands": "paper"},
    "crnn-envelope": {"arch": "crnn", "features": "envelope", "bands": "paper"},
    "vemg2pose": {"arch": "vemg2pose", "features": "raw", "bands": "paper"},
}
# the kinds a bundle can hold (and the rotation augmentation applies to)
COVARIANCE_KINDS = tuple(k for k, v in MODEL_KINDS.items() if v["features"] == "cmts")
FEATURE_NAMES = {"cmts": "covariance features", "tdf": "time-domain features",
                 "raw": "raw EMG windows", "envelope": "EMG envelope windows"}
