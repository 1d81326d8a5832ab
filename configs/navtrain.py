"""Paper-faithful DriveFuture settings for NAVSIM navtrain (the paper's model table and setup).

Load with `--config configs/navtrain.py`; override any field with `--config.a.b=value`. The
paper's numbers come from `drivefuture_jax.paper`, the one table of them.
"""

import ml_collections

from drivefuture_jax import paper


def get_config() -> ml_collections.ConfigDict:
  c = ml_collections.ConfigDict()
  c.seed = 0

  # ---- model -------------------------------------------------------------------------------
  m = c.model = ml_collections.ConfigDict()
  # camera (the paper's model) | bev_raster (privileged perception, for analysis: the ground-
  # truth BEV rasters of data.raster_* through a conv stem into the same BEV tokens; the camera
  # fields image_size, num_frames, num_views, anchor_grid and backbone do not apply to it)
  m.perception = "camera"
  m.raster_anchor_grid = (24, 32)  # bev_raster: stem features pooled to this grid
  m.backbone = paper.BACKBONE  # vovnet99 (V2-99) | resnet34 | tiny
  m.backbone_width = 32  # only for the tiny CNN
  m.backbone_norm = "frozen_bn"  # frozen_bn (affine Params) | group_norm
  # Pretrained trunk, a torch.save file read without torch (models/pretrained.py): DD3D's
  # dd3d_det_final.pth for vovnet99, timm's resnet34 or ese_vovnet99b weights; "" = random init.
  m.backbone_weights = ""
  m.backbone_weights_format = "auto"  # auto | timm | dd3d (DD3D/vovnet-detectron2 names, BGR)
  m.image_size = paper.IMAGE_SIZE  # (H, W) of each stitched panorama
  m.num_frames = paper.NUM_FRAMES  # t and t - 0.5 s
  m.num_views = paper.NUM_VIEWS  # front (L0, F0, R0) and rear (L2, B0, R2) panoramas
  m.anchor_grid = paper.ANCHOR_GRID  # image features pooled to this grid per view
  m.bev_grid = paper.BEV_GRID  # 64 learnable BEV queries
  m.bev_layers = paper.BEV_LAYERS  # query decoder layers: self-attn, cross-attn to images, FFN
  m.d_model = paper.D_MODEL
  m.num_heads = paper.NUM_HEADS
  m.ffn_dim = paper.FFN_DIM  # FFN width of BEV encoder and DiT blocks
  m.status_dim = paper.STATUS_DIM  # driving command (4), velocity (2), acceleration (2)
  m.bev_classes = paper.BEV_CLASSES
  m.bev_size = paper.BEV_SIZE  # BEV semantic map, 0.25 m per pixel
  m.horizon = paper.HORIZON  # 8 poses at 0.5 s
  m.dt = paper.DT
  # Per-step (dx, dy) statistics: set by train.py from data.traj_stats, kept in config.json.
  m.traj_mean = paper.NAVTRAIN_TRAJ_MEAN
  m.traj_std = paper.NAVTRAIN_TRAJ_STD
  m.wm_queries = paper.WM_QUERIES  # K future queries
  m.wm_layers = paper.WM_LAYERS
  m.wm_ffn_dim = paper.WM_FFN_DIM
  m.dit_layers = paper.DIT_LAYERS
  m.dit_heads = paper.DIT_HEADS
  m.action_tokens = "single"  # single (one noisy action token) | per_step (8 tokens)
  # compute dtype: bfloat16 as the paper trains (float32 parameters, float32 accumulation), or
  # float32
  m.dtype = "bfloat16"
  # ablation switches of the paper
  m.use_wm = True
  m.use_wm_to_dit = True
  m.use_interact = True
  m.future_frame_offset = paper.FUTURE_FRAME_OFFSET  # t_f = 1.5 s at 2 Hz

  # ---- diffusion (design choice 1) ---------------------------------------------------------
  d = c.diffusion = ml_collections.ConfigDict()
  d.num_train_timesteps = paper.NUM_TRAIN_TIMESTEPS
  d.beta_schedule = paper.BETA_SCHEDULE
  d.clip_sample = True
  d.clip_range = 4.0  # (dx, dy) in standard deviations; (sin, cos) always [-1, 1]

  # ---- sampler: Progressive Foresight Guidance ---------------------------------------------
  s = c.sampler = ml_collections.ConfigDict()
  s.num_proposals = paper.NUM_PROPOSALS
  s.method = "ddpm"  # ddpm (all training steps) | ddim
  s.num_steps = paper.NUM_TRAIN_TIMESTEPS
  s.use_dspcfg = True  # PFG on
  s.use_kinematic_extrap = True
  s.w_kin_max = paper.W_KIN_MAX
  s.rho = paper.RHO
  s.w_tw_max = paper.W_TW_MAX
  s.nu = paper.NU
  # medoid (design choice 7) | mean (the proposals' mean pose, ours) | scorer: the GTRS-Dense
  # scorer run scorer_run picks among the proposals ("proposals") or proposals and its
  # vocabulary ("proposals+vocab"; "" = the run's)
  s.selection = "medoid"
  s.scorer_run = ""
  s.scorer_candidates = ""

  # ---- training ------------------------------------------------------------------------------
  t = c.train = ml_collections.ConfigDict()
  t.p_gt = paper.P_GT
  t.p_kin = paper.P_KIN
  t.p_null = paper.P_NULL
  t.lambda_plan = paper.LAMBDA_PLAN
  t.lambda_bev = paper.LAMBDA_BEV
  t.force_alpha_one = False
  # implicit (adapter + LatentAlign, the paper's) | mse (regress the predicted future latent onto
  # the pooled future BEV tokens: Table 4's MSE row, with model.use_interact=False)
  t.future_supervision = "implicit"
  t.lambda_future = 1.0  # weight of the MSE term
  # (timestep, noise) draws per scene in the planning loss (ours; the paper's is 1): the scene is
  # encoded once and the denoiser runs on K noisy copies, K times the DDPM samples per step
  t.noise_samples = 1
  t.latent_align_beta = paper.LATENT_ALIGN_BETA  # per epoch (design choice 3)
  t.latent_align_e0 = paper.LATENT_ALIGN_E0  # fraction of the epochs
  t.epochs = paper.EPOCHS
  t.batch_size = paper.BATCH_SIZE  # per device: 16 x 8 GPUs x 5 accumulation = 640 per update
  t.grad_accum = paper.GRAD_ACCUM
  t.optimizer = "adam"  # adam | adamw | sgd
  t.learning_rate = paper.LEARNING_RATE
  t.grad_clip = paper.GRAD_CLIP
  t.warmup_steps = 0
  t.cosine_decay = False
  t.ema_decay = 0.0  # 0 disables EMA
  t.checkpoint_keep = 3
  t.checkpoint_every_epochs = 1
  t.log_every = 50
  # a run (or <run>/checkpoints/<step>) to start from: matching parameters copied (e.g. a planner
  # trained with model.use_wm=False), new ones initialised, optimizer fresh
  t.init_from = ""
  t.wandb_project = ""  # a Weights & Biases project to log to (needs `pip install wandb`)
  # validation: the loss parts on the first val_max_tokens tokens of a split (feature cache),
  # every val_every_epochs epochs (0: only at the end), logged as split "val"
  t.val_split = ""
  t.val_every_epochs = 0
  t.val_max_tokens = 512

  # ---- data ----------------------------------------------------------------------------------
  data = c.data = ml_collections.ConfigDict()
  data.train_split = "navtrain"
  data.test_split = "navtest"
  data.num_workers = 8  # grain prefetch processes (0: decode in the training process)
  data.prefetch = 2  # batches per grain worker, and device batches queued ahead
  # feature cache (`python -m drivefuture_jax.runs.cache`); its content hash covers these
  data.cache_dir = ""  # "" = $NAVSIM_EXP_ROOT/training_cache/drivefuture_<settings hash>
  data.cache_workers = 8  # processes building the cache
  data.crop_top_bottom = paper.CROP_TOP_BOTTOM  # TransFuser crops, fractions of the image
  data.crop_sides = paper.CROP_SIDES  # side cameras (L0, R0, L2, R2) only
  data.bev_pixel_size = paper.BEV_PIXEL_SIZE  # metres per BEV label cell (model.bev_size cells)
  # bev_raster perception: raster cells (rows along x), metres per cell, x of the first row
  # 48 m x 64 m: 8 m behind to 40 m ahead, 32 m to each side (all the BEV labels' area)
  data.raster_size = (96, 128)
  data.raster_pixel_size = 0.5
  data.raster_x_min = -8.0
  data.num_agents = 30  # nearest vehicle boxes kept for agent heads
  data.jpeg_quality = 90  # cached panoramas
  data.allow_missing_history = False  # True: repeat frame t where t - 0.5 s has no images
  # Trajectory statistics: "" the training split's own (from its feature cache), "navtrain"
  # navtrain's published ones, or a `python -m drivefuture_jax.data.stats` file.
  data.traj_stats = ""
  return c
