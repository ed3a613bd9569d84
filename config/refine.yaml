# Language refinement for offroad_vla_build_sft / offroad_vla_build_orpo (--refine-config).
# The offline refiner is the default: deterministic, no network
# (offroad_vla_training/language/refine.py).
backend: offline            # offline | llm
use_occupancy: true         # Stage 1 obstacles from occupancy/<ts>.npy when present
use_caption: true           # carry surface / light words over from the raw caption

offline:                    # thresholds; fractions are of the XY path length
  straight_ratio: 0.04      # |lateral offset| / length below this: straight
  flat_grade: 0.012         # level overall unless |dz| / length and |dz| exceed these
  flat_dz: 0.15
  segment_grade: 0.02       # the same per third of the path (where the slope changes)
  segment_dz: 0.1
  neighbours: 24            # Stage 2: similar drives retrieved from other sequences
  turn_bands: [0.4, 0.8]    # percentiles: gentle | moderate | sharp
  slope_bands: [0.4, 0.8]   # percentiles: gentle | steady | steep
  speed_change: 0.05        # mean speed vs the first interval's: slow down | keep | speed up

llm:                        # optional OpenAI-compatible chat endpoint (backend: llm)
  url: null                 # e.g. http://127.0.0.1:8000/v1 ; or env OFFROAD_REFINE_URL
  model: null               # or env OFFROAD_REFINE_MODEL
  api_key_env: OFFROAD_REFINE_API_KEY   # name of the variable holding the key
  timeout_s: 60
  max_tokens: 300
  temperature: 0.0
