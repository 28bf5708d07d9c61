"""skillmemo.study.research: the research studies, apart from the product study.

Each answered a question that is now recorded in EXPERIMENTS.md, and stays runnable as a
subcommand of ``skillmemo-study`` (``fewshot``, ``fewshot-study``, ``prechecks``, ``objective``,
``selffill``).  They build on the product study (``..common``, ``..memory_check``, ``..stats``,
``..experiment``); the product study does not import them.  See ``study/README.md``.
"""
