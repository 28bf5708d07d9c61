"""skillmemo.study: the studies, on top of the other parts; each is a subcommand of ``skillmemo-study``.

The product study (what a user runs on their own policy and fleet):

* :mod:`.experiment`        ``Experiment`` / ``ExperimentConfig`` / ``PRESETS``: the main study (no subcommand): demos,
                            training, banks in a real memd, the lambda/delta choice, evaluation, ablations, the fleet
* :mod:`.memory_check`      ``skillmemo-study memory-check``: does memory help this policy? paired on/off on any env
* :mod:`.curve`             ``skillmemo-study curve``: a learning curve, success on validation seeds against training
                            steps and CPU-hours, with inference-time variants; resumable
* :mod:`.common`            what the studies share: atomic JSON writes, chunk windows, fleet summary
* :mod:`.layout`            where the main study keeps everything, and the typed records it writes and reads back
* :mod:`.report`            ``report.md``, ``summary.json`` and plots from the result files
* :mod:`.fleet`             one robot process of the lifelong fleet (``skillmemo-robot``)
* :mod:`.stats`             Wilson intervals and paired differences (Newcombe, McNemar)
* :mod:`.cli`               ``skillmemo-study``: the main study, or a study by subcommand

The research studies (``study/research/``: questions answered, recorded in EXPERIMENTS.md; still runnable):

* :mod:`.research.fewshot`           ``skillmemo-study fewshot``: in-process few-shot memory mechanisms on held-out pairs
                                     (and the few-shot studies' data: ``split_held``, ``fewshot_data``, ``k_demos``)
* :mod:`.research.fewshot_study`     ``skillmemo-study fewshot-study``: k demos of unseen pairs in memory vs fine-tuning
* :mod:`.research.prechecks`         ``skillmemo-study prechecks``: small models, offline pre-checks P0-P3 per variant and layout
* :mod:`.research.fewshot_objective` ``skillmemo-study objective``: retrieval-conditioned training against base-m, memory off
* :mod:`.research.selffill`          ``skillmemo-study selffill``: a self-filling memory against frozen memory and none

Imports only go down: the study uses protocol, client, memory_server, policy_client and sim_bridge;
none of them imports the study.  The research studies may use the product study's modules; the
product study never imports a research study (``tests/study/test_cli.py``).
"""
