{type: charuco, squares_x: 5, squares_y: 8, square_length: 0.32, marker_length: 0.25,
  dictionary: DICT_4X4_50, legacy_pattern: false}
