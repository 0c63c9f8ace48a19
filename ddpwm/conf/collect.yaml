# Offline dataset collection: python -m ddpwm.data.collect env=wall episodes=100 output_dir=data/wall
# Image size and task options come from the env group (env.kwargs), e.g. env.kwargs.image_size=64.
defaults:
  - env: wall
  - override hydra/job_logging: stdout
  - _self_

episodes: 100
output_dir: null          # required: the dataset folder (shards + manifest.json); a rerun resumes it
episode_length: ${env.episode_length}   # env steps per episode, >= 1 (frames = steps + 1)
shard_size: 50            # episodes per MCAP shard (one worker writes one shard)
workers: 2                # spawn worker processes; 0 collects in this process (SIGINT/SIGTERM stop them cleanly)
seed: 0                   # run seed; episode i uses SeedSequence([seed, i])
progress: true

hydra:
  run:
    dir: .
  output_subdir: null
