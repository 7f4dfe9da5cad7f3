# The leaderboard CI rebuilds from scratch (blurbench report --suite reports/suite.yaml --check).
# {shared} is ../shared/data beside the checkout, {work} the suite's work folder; jobs whose inputs are missing are
# skipped (and the baseline check then reports them as missing). data_kind: real | semi-synthetic | synthetic — the
# leaderboard ranks each kind in its own table (slam jobs find theirs from the input).
jobs:
  # other systems' published estimates against the official TUM ground truth (evo's conventions)
  - {name: tum/fr1_xyz-rgbdslam, kind: eval, alignment: se3, data_kind: real,
     est: "{shared}/tum_groundtruth/freiburg1_xyz-rgbdslam.txt", gt: "{shared}/tum_groundtruth/freiburg1_xyz-groundtruth.txt"}
  - {name: tum/fr1_xyz-orb_kf_mono, kind: eval, alignment: sim3, data_kind: real,
     est: "{shared}/tum_groundtruth/freiburg1_xyz-ORB_kf_mono.txt", gt: "{shared}/tum_groundtruth/freiburg1_xyz-groundtruth.txt"}
  - {name: tum/fr2_desk-orb, kind: eval, alignment: se3, data_kind: real,
     est: "{shared}/tum_groundtruth/fr2_desk_ORB.txt", gt: "{shared}/tum_groundtruth/fr2_desk_groundtruth.txt"}
  - {name: tum/fr2_desk-orb_kf_mono, kind: eval, alignment: sim3, data_kind: real,
     est: "{shared}/tum_groundtruth/fr2_desk_ORB_kf_mono.txt", gt: "{shared}/tum_groundtruth/fr2_desk_groundtruth.txt"}
  # synthesized blur scored against its own sharp ground truth: the floor a deblurring method must beat
  - {name: synth/demo-motion-no-deblur, kind: synthesize, seq: demo,
     seq_options: {width: 160, height: 120, num_frames: 16}, subframes: 7, exposure: 1.0, preview: false}
  - {name: synth/demo-mixed-no-deblur, kind: synthesize, seq: demo,
     seq_options: {width: 160, height: 120, num_frames: 16}, subframes: 7, exposure: 1.0, defocus: true,
     preview: false}
  - {name: synth/7scenes-motion-no-deblur, kind: synthesize, seq: "{shared}/7scenes_redkitchen",
     start: 100, max_frames: 6, subframes: 8, exposure: 1.0, preview: false}
  # the kitchen benchmark suite's recipe (blurbench bench slam), short: real 7-Scenes frames at 10 Hz with 8 ms
  # exposures and bursts of 100 ms ones, noise, depth integrated over the exposure
  - {name: synth/7scenes-bursts-no-deblur, kind: synthesize, seq: "{shared}/7scenes_redkitchen", start: 130,
     max_frames: 40, stride: 3, subframes: 11, exposure: 3.0, exposure_min: 0.25, schedule: bursts, burst_every: 30,
     burst_length: 10, burst_phase: 20, noise: true, workers: 2, preview: false}
  # a small detector study: demo pairs (motion, defocus, mixed) and the real GoPro pair, ten metrics
  - {name: synth/demo-pairs-no-deblur, kind: synthesize, seq: demo, seq_options: {width: 160, height: 120, num_frames: 24},
     pairs: true, subframes: 9, exposure: 1.0, focal_length_mm: 25, f_number: 1.2, focus_m: 0.8, seed: 3, preview: false}
  - {name: study/demo-gopro-10-metrics, kind: rank,
     pairs: ["{work}/synth/demo-pairs-no-deblur-data", "{shared}/gopro_pairs"],
     metrics: [s3, jnb, mlv, cpbd, blur_effect, lapv, teng, brisque, niqe, piqe]}
  # blurbench slam itself: the demo (mixed blur, Kinect-like sensor, 10 Hz), the kitchen bursts above, and real
  # 7-Scenes frames (ATE; renders of keyframes and held-out views against the sharp ground truth where it exists)
  - {name: slam/demo-mixed-24, kind: slam, seq: demo, demo: {frames: 24, blur: mixed}, width: 160, height: 120,
     threads: 2}
  - {name: slam/7scenes-bursts-40, kind: slam, seq: "{work}/synth/7scenes-bursts-no-deblur-data", width: 160,
     height: 120, threads: 2}
  - {name: slam/7scenes-redkitchen-60, kind: slam, seq: "{shared}/7scenes_redkitchen", max_frames: 60, width: 160,
     height: 120, threads: 2}
