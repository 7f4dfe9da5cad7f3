# blurbench sweep reports/sweeps/kitchen.yaml --out out/sweeps/kitchen --executor dask --workers 2
#
# 3 configurations x 2 seeds of `blurbench slam` on the blurred 7-Scenes kitchen suite: the input of
# `blurbench bench slam --suite kitchen` (blurbench.slam.bench.kitchen_synth_config), synthesized once per seed into
# OUT/inputs/ and shared by the configurations: real redkitchen frames 130-439 at 10 Hz (stride 3), 8 ms exposures
# with bursts of 100 ms ones (10 of every 30 input frames, the burst phase drawn from the seed), Poisson-Gaussian
# noise, depth integrated over the exposure. Six kitchen SLAM runs and their two inputs; rerun the same command to
# resume.
# {shared} is ../shared/data beside the checkout (or --shared-data DIR).
kind: slam
data_kind: semi-synthetic
sequences:
  kitchen:
    seq: "{shared}/7scenes_redkitchen"
    synthesize: {start: 130, max_frames: 103, stride: 3, subframes: 11, exposure: 3.0, exposure_min: 0.25,
                 schedule: bursts, burst_every: 30, burst_length: 10, burst_phase: null, noise: true, preview: false,
                 workers: 1}
seeds: 2
base: {width: 320, height: 240, threads: 1}  # one thread per job: the executor runs --workers jobs at once
configurations:
  default: {}
  "off": {blur_handling: "off"}  # every frame treated as sharp
  all: {blur_handling: all}      # every frame deblurred and mapped as blurry
