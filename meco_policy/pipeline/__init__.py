"""The data/run layer: from episode files to a trained, evaluated and reported run. Imports `model`, never the commands.

Data and run assets:

    atomic              atomic file writes
    frame_cache         FrameCache: tokenizer latents and teacher tokens of every dataset frame, cached on disk
    encoders            RunEncoders: the frozen tokenizer, teacher and instruction tokenizer of a run
    run_assets          the dataset (collected or converted), tokenizer and cache a run needs, built when missing
    windows             training windows from the cache and the resumable sharded sampler
    normalization       mean/std normalisation of state and actions
    checkpoint          the checkpoint folder format: atomic save, verified load, resume
    restore             a run's model and encoders back from its checkpoint
    configuration_policy PolicyConfig, TrainConfig, EvalConfig, AblateConfig (every run default, once)

Training and the deployable policy:

    metrics_log         metrics.jsonl: append, trim on resume, read
    loss_curve          loss_curve.png of a run
    distributed         torchrun ranks, the loop's collectives, every rank's RNG state
    training            the training loop (AdamW + cosine, checkpoints, resume)
    temporal_ensemble   ACT-style ensembling of overlapping action chunks
    modeling_policy     MecoPolicy and load_policy: the deployed graph as a closed-loop policy
    privileged          privileged-state MLP baseline (benchmarks only)

Measuring runs:

    episode_metrics     SR / PR / CR / CT of episodes and the paper's table layout
    evaluation          closed-loop rollouts in gymnasium envs, results.json and videos
    image_metrics       PSNR and SSIM
    confidence          mean and 95% confidence half-width over seeds
    offline_metrics     video PSNR / SSIM and action MSE of a run on held-out windows
    ablation            the variant x seed ablation sweep
    probe               the depth probe of the deployed tokens
    report_tables       the markdown results tables
"""
