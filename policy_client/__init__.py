"""skillmemo.policy_client: the robot side of SkillMemo (torch, under the ``policy`` extra).

An EGTS Mixture-of-Experts Diffusion Policy whose gates can be steered by a skill memory.

Modules (import them directly; this package itself imports nothing heavy, so the numpy-only
``env`` and ``config`` modules work in a core install)::

    config      validated config dataclasses: ModelConfig, TrainConfig, MemoryBuildConfig, FusionConfig
    env         ManipulationEnv / StepResult: the environment contract (numpy only)
    moe         EGTS MoE layer: router on (h, chunk position), top-k after fusion, load balancing, z-loss
    pid         PID synergy loss L_PID with a differentiable plug-in estimator
    diffusion   DDPM schedule and DDIM sampling
    model       EGTSPolicy: obs encoder (memory key space), MoE FiLM-conv denoiser, normalisers
    dataset     EpisodeDataset: To-obs / H-action windows over protocol.episodes.Episode or MCAP files
    trainer     seeded Trainer with EMA and tqdm; build_policy, train_policy
    memory      build_memory: segments of L steps -> (mean h, L x N gates) entries in any Memory
    fusion      g' = lam*g + (1-lam)*mean_n v_n[t'(j)] with the chunk/segment alignment timeline
    runtime     SkillMemoPolicy: act()/telemetry()/end_episode() with deadline, fallback, lifelong use;
                load_policy(ckpt, connect=...) factory for ``skillmemo-sim eval``
    rollout     a generic control loop over any ManipulationEnv
    checkpoint  save/load with config, normalisation stats and feature-space id
    cli         ``python -m skillmemo.policy_client train | build-memory | info``

Minimal use::

    from skillmemo.policy_client.config import ModelConfig, TrainConfig, MemoryBuildConfig, FusionConfig
    from skillmemo.policy_client.trainer import train_policy
    from skillmemo.policy_client.memory import build_memory
    from skillmemo.policy_client.runtime import SkillMemoPolicy
    from skillmemo.protocol.client import MemoryClient

    res, ds = train_policy("demos/", ModelConfig(obs_dim=62, action_dim=5, task_vocab=(6, 4)), TrainConfig())
    mem = MemoryClient("tcp/127.0.0.1:7447", timeout=0.05)
    build_memory(res.policy, "demos/", mem, MemoryBuildConfig(bank="skills"))
    robot = SkillMemoPolicy(res.policy, mem, FusionConfig(bank="skills", lam=0.5, top_n=4))
    robot.reset(task, task_tokens); action = robot.act(obs); ...; robot.end_episode(success)
"""
