"""The parts of the evaluation (:mod:`export.evaluate`, the command and its facade).

:mod:`export.evaluation.protocols`
    the protocols on recordings: intra folds, leave one subject out, cross-session (a model
    frozen into a bundle, run on the re-donned session through the device path), new person
    (a population model run on a person's later session, adapting, and calibrated on their
    first minutes);
:mod:`export.evaluation.selection`
    which recordings an evaluation uses (named files, emg2pose users, re-donned pairs) and
    the checks made on all of them before any training;
:mod:`export.evaluation.report`
    the tables and the report: ``results.csv``, ``report.md``, ``per_joint.png``,
    ``new_person.png`` and the ``partial_results.csv`` of an interrupted evaluation.

The metrics are :mod:`export.metrics` (one definition, shared with ``predict``).
"""
