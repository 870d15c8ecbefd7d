"""Reports over evaluation results (tables, figures); they read eval logs, never run a policy.

- ``subtask_report``: subtask tables in the layout of the thesis's Table 5.2 and failure-mode
  counts of a list of trials;
- ``ablation_report``: one report over the runs of a ``train.py -m`` sweep;
- ``study_report``: a study's table of checkpoints with their training cost, and learning
  curves (``python -m diffpour.analysis.study_report``).

Not to be confused with the repository's ``reports/`` folder, which holds results they wrote.
"""
