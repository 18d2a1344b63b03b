main: k0
board: board.yaml
world_board: world_board.yaml
fps: 30.0
sensors:
- {id: k0, sensor_id: 0}
- {id: k1, sensor_id: 1}
