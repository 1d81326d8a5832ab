"""The paper's settings in one table: every default that is "the paper's" is read from here.

configs/navtrain.py, the constructors' defaults (DriveFuture, FeatureSettings, LossConfig,
PFGSchedule, DDPMSchedule, SamplerConfig, TrainSettings, OptimizerSettings) and the published
navtrain statistics all take their values from these names, so a number is written once. Values
marked "choice N" are the pinned choices the paper leaves open (docs/design.md); "NAVSIM" marks
the benchmark's own conventions.
"""

from __future__ import annotations

# ---- inputs (Sec. 4.1, App. B.1) ---------------------------------------------------------------
IMAGE_SIZE = (512, 2048)  # (H, W) of each stitched panorama
NUM_FRAMES = 2  # t and t - 0.5 s
NUM_VIEWS = 2  # front (L0, F0, R0) and rear (L2, B0, R2) panoramas
FRONT_CAMERAS = ("CAM_L0", "CAM_F0", "CAM_R0")
REAR_CAMERAS = ("CAM_L2", "CAM_B0", "CAM_R2")
CROP_TOP_BOTTOM = 28 / 1080  # TransFuser's camera crops, as fractions of the image
CROP_SIDES = 416 / 1920  # side cameras (L0, R0, L2, R2) only
STATUS_DIM = 8  # driving command (4), velocity (2), acceleration (2)
HORIZON = 8  # poses of the planned trajectory (NAVSIM)
DT = 0.5  # seconds between poses (NAVSIM)
FUTURE_FRAME_OFFSET = 3  # t_f = 1.5 s at 2 Hz
BEV_SIZE = (128, 256)  # BEV semantic map cells
BEV_PIXEL_SIZE = 0.25  # metres per BEV cell
BEV_CLASSES = 7

# ---- model (Sec. 3, App. B) --------------------------------------------------------------------
BACKBONE = "vovnet99"  # V2-99 (VoVNet-99-eSE)
ANCHOR_GRID = (16, 64)  # image features pooled per view
BEV_GRID = (8, 8)  # 64 learnable BEV queries
BEV_LAYERS = 2
D_MODEL = 256
NUM_HEADS = 8
FFN_DIM = 1024  # BEV encoder and DiT blocks
WM_QUERIES = 16  # K future queries of the latent dynamics predictor
WM_LAYERS = 4
WM_FFN_DIM = 2048
DIT_LAYERS = 5
DIT_HEADS = 8

# ---- diffusion and Progressive Foresight Guidance (Sec. 3.5; choice 1) -------------------------
NUM_TRAIN_TIMESTEPS = 100  # choice 1
BETA_SCHEDULE = "squaredcos_cap_v2"  # choice 1
NUM_PROPOSALS = 100
W_KIN_MAX = 1.5
RHO = 0.7
W_TW_MAX = 2.5
NU = 0.3

# ---- training (Sec. 3.4, 4.1) ------------------------------------------------------------------
P_GT, P_KIN, P_NULL = 0.4, 0.4, 0.2  # conditioning-source randomisation
LAMBDA_PLAN = 10.0
LAMBDA_BEV = 10.0
LATENT_ALIGN_BETA = 0.25  # per epoch (choice 3)
LATENT_ALIGN_E0 = 0.83  # fraction of the epochs
EPOCHS = 100
BATCH_SIZE = 16  # per device
NUM_DEVICES = 8
GRAD_ACCUM = 5  # 16 x 8 x 5 = 640 samples per update
LEARNING_RATE = 1e-4  # Adam
GRAD_CLIP = 1.0

# ---- trajectory normalisation (choice 4): navtrain's published per-step (dx, dy) statistics ----
NAVTRAIN_TRAJ_MEAN = (2.9502, 0.0607)
NAVTRAIN_TRAJ_STD = (4.5253, 5.0728)
