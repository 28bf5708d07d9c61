"""skillmemo.study: the studies, on top of the four parts; each is a subcommand of ``skillmemo-study``.

* :mod:`.experiment`        ``Experiment`` / ``ExperimentConfig`` / ``PRESETS``: the main study (no subcommand): demos,
                            training, banks in a real memd, the lambda/delta choice, evaluation, ablations, the fleet
* :mod:`.memory_check`      ``skillmemo-study memory-check``: does memory help this policy? paired on/off on any env
* :mod:`.fewshot`           ``skillmemo-study fewshot``: in-process few-shot memory mechanisms on held-out pairs
* :mod:`.fewshot_study`     ``skillmemo-study fewshot-study``: k demos of unseen pairs in memory vs fine-tuning, test seeds
* :mod:`.prechecks`         ``skillmemo-study prechecks``: small models, offline pre-checks P0-P3 per variant and layout
* :mod:`.fewshot_objective` ``skillmemo-study objective``: retrieval-conditioned training against base-m, memory off
* :mod:`.selffill`          ``skillmemo-study selffill``: a self-filling memory against frozen memory and none, in sequence
* :mod:`.common`            what the studies share: atomic JSON writes, chunk windows, few-shot data, fleet summary
* :mod:`.layout`            where the main study keeps everything, and the typed records it writes and reads back
* :mod:`.report`            ``report.md``, ``summary.json`` and plots from the result files
* :mod:`.fleet`             one robot process of the lifelong fleet (``skillmemo-robot``)
* :mod:`.stats`             Wilson intervals and paired differences (Newcombe, McNemar)
* :mod:`.cli`               ``skillmemo-study``: the main study, or a study by subcommand

Imports only go down: the study uses protocol, memory_server, policy_client and sim_bridge;
none of them imports the study.
"""
