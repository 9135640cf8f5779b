"""Learning while in use: labels on the device, the kept data, the learner's decisions.

- :mod:`edge.learning.keep`: the bounded ring of kept segments on disk (the contract between
  the daemon, which writes it, and the learner, which reads it);
- :mod:`edge.learning.decisions`: the decisions log both of them append to, and its counts;
- :mod:`edge.learning.rollback`: the daemon's judgement of a swap by its live error;
- :mod:`edge.learning.labels`: the daemon's label sources (``--labels lsl:NAME|camera:N``);
- :mod:`edge.learning.collect`: the label collector, which fills the ring while the daemon runs;
- :mod:`edge.learning.sync`: the labels' delay behind the EMG (the one definition).

The learner itself (``trr-edge learn``) needs PyTorch, in the ``learn`` extra; the daemon
never imports it.
"""
