"""Paper-faithful DriveFuture settings for NAVSIM navtrain (the paper's model table and setup).

Load with `--config configs/navtrain.py`; override any field with `--config.a.b=value`.
"""

import ml_collections


def get_config() -> ml_collections.ConfigDict:
  c = ml_collections.ConfigDict()
  c.seed = 0

  # ---- model -------------------------------------------------------------------------------
  m = c.model = ml_collections.ConfigDict()
  m.backbone = "vovnet99"  # vovnet99 (V2-99) | resnet34 | tiny
  m.backbone_width = 32  # only for the tiny CNN
  m.backbone_norm = "frozen_bn"  # frozen_bn (affine Params) | group_norm
  m.image_size = (512, 2048)  # (H, W) of each stitched panorama
  m.num_frames = 2  # t and t - 0.5 s
  m.num_views = 2  # front (L0, F0, R0) and rear (L2, B0, R2) panoramas
  m.anchor_grid = (16, 64)  # image features pooled to this grid per view
  m.bev_grid = (8, 8)  # 64 learnable BEV queries
  m.bev_layers = 2  # BEV query decoder layers (self-attn, cross-attn to image tokens, FFN)
  m.d_model = 256
  m.num_heads = 8
  m.ffn_dim = 1024  # FFN width of BEV encoder and DiT blocks
  m.status_dim = 8  # driving command (4), velocity (2), acceleration (2)
  m.bev_classes = 7
  m.bev_size = (128, 256)  # BEV semantic map, 0.25 m per pixel
  m.horizon = 8  # 8 poses at 0.5 s
  m.dt = 0.5
  # Per-step (dx, dy) statistics: set by train.py from data.traj_stats, kept in config.json.
  m.traj_mean = (2.9502, 0.0607)
  m.traj_std = (4.5253, 5.0728)
  m.wm_queries = 16  # K future queries
  m.wm_layers = 4
  m.wm_ffn_dim = 2048
  m.dit_layers = 5
  m.dit_heads = 8
  m.action_tokens = "single"  # single (one noisy action token) | per_step (8 tokens)
  # compute dtype: bfloat16 as the paper trains (float32 parameters, float32 accumulation), or
  # float32
  m.dtype = "bfloat16"
  # ablation switches of the paper
  m.use_wm = True
  m.use_wm_to_dit = True
  m.use_interact = True
  m.future_frame_offset = 3  # t_f = 1.5 s at 2 Hz

  # ---- diffusion (design choice 1) ---------------------------------------------------------
  d = c.diffusion = ml_collections.ConfigDict()
  d.num_train_timesteps = 100
  d.beta_schedule = "squaredcos_cap_v2"
  d.clip_sample = True
  d.clip_range = 4.0  # (dx, dy) in standard deviations; (sin, cos) always [-1, 1]

  # ---- sampler: Progressive Foresight Guidance ---------------------------------------------
  s = c.sampler = ml_collections.ConfigDict()
  s.num_proposals = 100
  s.method = "ddpm"  # ddpm (all training steps) | ddim
  s.num_steps = 100
  s.use_dspcfg = True  # PFG on
  s.use_kinematic_extrap = True
  s.w_kin_max = 1.5
  s.rho = 0.7
  s.w_tw_max = 2.5
  s.nu = 0.3
  s.selection = "medoid"  # design choice 7 without a scorer

  # ---- training ------------------------------------------------------------------------------
  t = c.train = ml_collections.ConfigDict()
  t.p_gt = 0.4
  t.p_kin = 0.4
  t.p_null = 0.2
  t.lambda_plan = 10.0
  t.lambda_bev = 10.0
  t.force_alpha_one = False
  t.latent_align_beta = 0.25  # per epoch (design choice 3)
  t.latent_align_e0 = 0.83  # fraction of the epochs
  t.epochs = 100
  t.batch_size = 16  # per device: 16 x 8 GPUs x 5 accumulation = 640 samples per update
  t.grad_accum = 5
  t.optimizer = "adam"  # adam | adamw | sgd
  t.learning_rate = 1e-4
  t.grad_clip = 1.0
  t.warmup_steps = 0
  t.cosine_decay = False
  t.ema_decay = 0.0  # 0 disables EMA
  t.checkpoint_keep = 3
  t.checkpoint_every_epochs = 1
  t.log_every = 50
  t.wandb_project = ""  # a Weights & Biases project to log to (needs `pip install wandb`)

  # ---- data ----------------------------------------------------------------------------------
  data = c.data = ml_collections.ConfigDict()
  data.train_split = "navtrain"
  data.test_split = "navtest"
  data.num_workers = 8  # grain prefetch processes (0: decode in the training process)
  data.prefetch = 2  # batches per grain worker, and device batches queued ahead
  # feature cache (`python -m drivefuture_jax.data.cache`); its content hash covers these
  data.cache_dir = ""  # "" = $NAVSIM_EXP_ROOT/training_cache/drivefuture_<settings hash>
  data.cache_workers = 8  # processes building the cache
  data.crop_top_bottom = 28 / 1080  # TransFuser's camera crops, as fractions of the image
  data.crop_sides = 416 / 1920  # side cameras (L0, R0, L2, R2) only
  data.bev_pixel_size = 0.25  # metres per BEV label cell (model.bev_size cells)
  data.num_agents = 30  # nearest vehicle boxes kept for agent heads
  data.jpeg_quality = 90  # cached panoramas
  data.allow_missing_history = False  # True: repeat frame t where t - 0.5 s has no images
  # Trajectory statistics: "" the training split's own (from its feature cache), "navtrain"
  # navtrain's published ones, or a `python -m drivefuture_jax.data.stats` file.
  data.traj_stats = ""
  return c
