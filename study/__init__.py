"""skillmemo.study: the one-command studies, on top of the four parts.

* :mod:`.experiment` ``Experiment`` / ``ExperimentConfig`` / ``PRESETS``: demos, training, banks in a
                     real memd, the lambda/delta choice on validation seeds, evaluation, ablations,
                     recordings and the lifelong fleet, resumable step by step
* :mod:`.report`     ``report.md``, ``summary.json`` and plots from the result files
* :mod:`.fleet`      one robot process of the lifelong fleet (``skillmemo-robot``)
* :mod:`.stats`      Wilson intervals and paired differences (Newcombe, McNemar)
* :mod:`.cli`        ``skillmemo-study``

Imports only go down: the study uses protocol, memory_server, policy_client and sim_bridge;
none of them imports the study.
"""
