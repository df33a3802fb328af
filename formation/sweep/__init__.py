"""Fault-injection campaigns: ``formation sweep``, from a laptop to a Dask cluster.

An experiment file (:mod:`~formation.sweep.experiment`) names a base scenario, axes over
scenario keys and a number of seeds; :mod:`~formation.sweep.plan` turns it into runs with
stable ids and seeds; :mod:`~formation.sweep.engine` runs them as Dask tasks;
:mod:`~formation.sweep.store` keeps every finished run's row on disk as it arrives (a sweep
resumes where it stopped); :mod:`~formation.sweep.aggregate`, :mod:`~formation.sweep.figures`
and :mod:`~formation.sweep.report` turn the table into intervals, figures and report.md.
``docs/sweeps.md`` is the user's guide.
"""

from formation.sweep.campaign import SweepResult, run_sweep
from formation.sweep.experiment import Experiment, ExperimentError, load_experiment

__all__ = ["Experiment", "ExperimentError", "SweepResult", "load_experiment", "run_sweep"]
