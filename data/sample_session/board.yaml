{type: charuco, squares_x: 7, squares_y: 5, square_length: 0.1, marker_length: 0.075,
  dictionary: DICT_5X5_100, legacy_pattern: false}
