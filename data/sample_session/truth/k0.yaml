image_width: 512
image_height: 424
camera_name: k0_ir
camera_matrix:
  rows: 3
  cols: 3
  data: [367.94274744641154, 0.0, 258.3344390274665, 0.0, 367.948401019162, 207.85541366467103,
    0.0, 0.0, 1.0]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [0.08335075336170092, -0.26460423982890613, -7.708432266784796e-05, -0.0002818363745986243,
    0.09954945480861027]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
projection_matrix:
  rows: 3
  cols: 4
  data: [367.94274744641154, 0.0, 258.3344390274665, 0.0, 0.0, 367.948401019162, 207.85541366467103,
    0.0, 0.0, 0.0, 1.0, 0.0]
