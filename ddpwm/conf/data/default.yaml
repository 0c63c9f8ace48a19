# TrajectoryDataModule over an MCAP dataset folder (`python -m ddpwm.data.collect env=... output_dir=DIR`
# writes one; `python -m ddpwm.data.ingest` converts DINO-WM's). Window = num_hist + num_pred frames taken
# every frameskip env steps; action/proprio z-scored with the training split's statistics (stats.json).
_target_: ddpwm.datamodules.TrajectoryDataModule
data_dir: null            # null: train.py makes a tiny smoke dataset
num_hist: ${env.num_hist}
num_pred: 1
frameskip: ${env.frameskip}
batch_size: 32
val_fraction: 0.1
split_seed: 42            # DINO-WM splits its episodes 90/10 with seed 42
num_workers: 0            # batches are gathered whole from memmaps: workers only add a copy (see bench)
encoder: ${encoder}       # encoder config: built only to fill the feature cache
use_cache: false          # true: batches carry `tokens` (B, T, N, D) from the feature cache under $DDPWM_CACHE_DIR
return_visual: null       # null: images without the cache, none with it
image_size: ${encoder.image_size}
image_cache: true         # frames decoded + resized once into a uint8 memmap; false: decode from MCAP per batch
cache_batch_size: 64
cache_autocast: null      # null: the encoder's own dtype; true: bf16 autocast (part of the cache key)
token_dtype: float16      # served tokens as cached; the model casts them on its device (float32: cast here)
strict: true              # a shard missing/altered vs manifest.json or a damaged episode is an error; false: skip them (one warning)
window_stride: 1
seed: ${oc.select:seed,0}
pin_memory: false
drop_last: true
progress: true
