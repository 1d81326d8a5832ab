"""GTRS-Dense scorer for NAVSIM navtrain: GTRS's recipe on the planner's data settings.

The planner's config (configs/navtrain.py) with a `scorer` section: the feature cache, splits and
image sizes are the planner's, so the scorer trains on the same cache. GTRS-Dense (NVlabs/GTRS,
navsim/agents/gtrs_dense): a 16,384-entry vocabulary for training and 8,192 at inference, 3
decoder layers, 8 heads, FFN 1024, Adam 2e-4, batch 22 per device, 20 epochs, half of the
vocabulary per step, imitation sigma 0.5, loss weights NC 3, DAC 3, TTC 4, EP 2, DDC 1, LK 2,
TL 3. Load with `--config configs/scorer_navtrain.py`; override with `--config.scorer.a=value`.
`drivefuture_jax.runs.scorer` maps the section to the scorer library's settings.
"""

import importlib.util
import pathlib

import ml_collections


def _load(name: str) -> ml_collections.ConfigDict:
  path = pathlib.Path(__file__).with_name(name)
  spec = importlib.util.spec_from_file_location(f"config_{path.stem}", path)
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module.get_config()


def scorer_section() -> ml_collections.ConfigDict:
  """The `scorer` section at GTRS-Dense's sizes (configs/scorer_demo.py shrinks it)."""
  s = ml_collections.ConfigDict()
  # ---- vocabulary (`python -m drivefuture_jax.scorer.vocab`) and targets ---------------------
  s.vocab_file = ""  # .npz of the training vocabulary ("" = build it into the run folder)
  s.vocab_size = 16384  # training vocabulary (GTRS)
  s.inference_vocab_file = ""  # .npz scored with the proposals at inference ("" = none)
  s.inference_vocab_size = 8192  # GTRS's inference vocabulary
  s.vocab_seed = 0
  s.vocab_split = "navtrain"  # whose human trajectories are clustered
  s.targets_dir = ""  # "" = $NAVSIM_EXP_ROOT/training_cache/scorer_targets_<vocab hash>
  s.target_workers = 16  # processes scoring scenes
  s.target_chunk = 2048  # vocabulary entries per PDM scorer call
  # ---- selection: argmax over the proposals (the paper) or proposals+vocab (GTRS) -----------
  s.candidates = "proposals"  # proposals | proposals+vocab
  w = s.selection = ml_collections.ConfigDict()
  w.imitation = 0.01
  w.traffic_light = 0.1
  w.collision = 0.5
  w.drivable_area = 0.5
  w.driving_direction = 0.5
  w.weighted = 3.0
  w.ttc = 5.0
  w.progress = 5.0
  w.lane_keeping = 2.0
  # ---- model ---------------------------------------------------------------------------------
  m = s.model = ml_collections.ConfigDict()
  m.backbone = "vovnet99"  # its own V2-99 (see drivefuture_jax/scorer/model.py)
  m.backbone_width = 32  # only for the tiny CNN
  m.backbone_norm = "frozen_bn"
  m.num_frames = 1  # the current frame, as GTRS
  m.num_views = 2  # front and rear panoramas
  m.anchor_grid = (16, 64)  # 1,024 image tokens per view, as GTRS's 512 x 2048 / 32
  m.context = "image"  # image (cross-attend image tokens, GTRS) | bev (the BEV tokens)
  m.bev_grid = (8, 8)  # context "bev" only
  m.bev_layers = 2  # context "bev" only
  m.d_model = 256
  m.num_heads = 8
  m.ffn_dim = 1024
  m.num_layers = 3
  m.decoder_self_attention = True
  m.num_poses = 40  # 4 s at 10 Hz
  m.status_dim = 8
  m.attention_block = 1024  # queries per block of the candidates' self-attention
  m.dtype = "bfloat16"
  # ---- training ------------------------------------------------------------------------------
  t = s.train = ml_collections.ConfigDict()
  t.learning_rate = 2e-4  # GTRS's agent (1e-4 in its yaml)
  t.optimizer = "adam"
  t.grad_clip = 0.0
  t.batch_size = 22  # per device (22 x 24 A100s in GTRS)
  t.epochs = 20
  t.vocab_keep = 0.5  # vocabulary dropout
  t.sigma = 0.5  # imitation temperature
  t.seed = 0
  t.log_every = 50
  lw = t.weights = ml_collections.ConfigDict()
  lw.no_at_fault_collisions = 3.0
  lw.drivable_area_compliance = 3.0
  lw.time_to_collision_within_bound = 4.0
  lw.ego_progress = 2.0
  lw.driving_direction_compliance = 1.0
  lw.lane_keeping = 2.0
  lw.traffic_light_compliance = 3.0
  lw.imitation = 1.0
  return s


def get_config() -> ml_collections.ConfigDict:
  c = _load("navtrain.py")
  c.scorer = scorer_section()
  return c
