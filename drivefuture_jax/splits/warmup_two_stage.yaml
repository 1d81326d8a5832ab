# NAVSIM warm-up two-stage split (a small navhard-like check), stage-2 data in
# $OPENSCENE_DATA_ROOT/warmup_two_stage. Lists and mapping come from the NAVSIM checkout.
name: warmup_two_stage
data_split: test
navsim_split: warmup_two_stage
two_stage_folder: warmup_two_stage
