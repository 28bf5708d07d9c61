"""skillmemo.policy_client: the robot side of SkillMemo (torch, under the ``policy`` extra).

An EGTS Mixture-of-Experts Diffusion Policy whose gates can be steered by a skill memory.

Modules (import them directly; this package itself imports nothing heavy, so the torch-free
``config`` module works in a core install)::

    config      validated config dataclasses: ModelConfig, TrainConfig, MemoryBuildConfig, FusionConfig
    moe         EGTS MoE layer: router on (h, chunk position), top-k after fusion, load balancing, z-loss
    pid         PID synergy loss L_PID: differentiable plug-in estimator, or classifier heads on expert outputs
    routing     task-information routing terms (plug-in / variational per token slot) and their warm-up schedule
    diffusion   DDPM schedule and DDIM sampling
    model       EGTSPolicy: obs encoder (memory key space), MoE FiLM-conv denoiser, normalisers
    dataset     EpisodeDataset: To-obs / H-action windows over protocol.episodes.Episode or MCAP files
    trainer     seeded Trainer with EMA and tqdm; build_policy, train_policy, model_config_for (dims from the data)
    memory      build_memory: segments of L steps -> (mean h, L x N gates) entries in any Memory
    fusion      g' = lam*g + (1-lam)*mean_n v_n[t'(j)] with the chunk/segment alignment timeline
    runtime     SkillMemoPolicy: act()/telemetry()/end_episode() with deadline, fallback, lifelong use;
                predict_action_chunk(obs); load_policy(ckpt, memory=spec, fusion=...) for ``skillmemo-sim eval``
    analysis    does the gate matter? routing information and the chunk's sensitivity to the weights
    diagnostics offline pre-checks P0-P3 with bootstrap intervals (``skillmemo-policy precheck``)
    action_memory  in-process memories of action chunks (research harness, no wire format): SDEdit prior,
                task-aware retrieval, retrieval-conditioned denoising (ModelConfig.retrieval_cond, off by default)
    checkpoint  save/load with config, normalisation stats and feature-space id
    cli         ``skillmemo-policy train | build-memory | info | precheck`` (also ``python -m skillmemo.policy_client``)

The environment and policy contracts (``ManipulationEnv``, ``StepResult``, ``Policy``) and the one
rollout loop (``run_episode``) are in ``skillmemo.protocol.contracts`` and ``skillmemo.protocol.rollout``.

Minimal use::

    from skillmemo.policy_client.config import ModelConfig, TrainConfig, MemoryBuildConfig, FusionConfig
    from skillmemo.policy_client.trainer import train_policy
    from skillmemo.policy_client.memory import build_memory
    from skillmemo.policy_client.runtime import SkillMemoPolicy
    from skillmemo.client.factory import open_memory

    res, ds = train_policy("demos/", {"n_experts": 5}, TrainConfig())  # obs/action dims, task vocab from the demos
    mem = open_memory("zenoh:tcp/127.0.0.1:7447", timeout=0.05)   # or "local", "local:/dir", "zenoh:robot.json5"
    build_memory(res.policy, "demos/", mem, MemoryBuildConfig(bank="skills"))
    robot = SkillMemoPolicy(res.policy, mem, FusionConfig(bank="skills", lam=0.5, top_n=4))
    robot.reset(task, task_tokens); action = robot.act(obs); ...; robot.end_episode(success)
"""
