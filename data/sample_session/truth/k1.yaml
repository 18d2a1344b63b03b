image_width: 512
image_height: 424
camera_name: k1_ir
camera_matrix:
  rows: 3
  cols: 3
  data: [361.5334426974412, 0.0, 251.89362735411504, 0.0, 361.384823729245, 204.8547508921615,
    0.0, 0.0, 1.0]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [0.08119156077323963, -0.268966985723762, 0.00018625063904997957, 0.0006074711142733507,
    0.09951187831155492]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
projection_matrix:
  rows: 3
  cols: 4
  data: [361.5334426974412, 0.0, 251.89362735411504, 0.0, 0.0, 361.384823729245, 204.8547508921615,
    0.0, 0.0, 0.0, 1.0, 0.0]
