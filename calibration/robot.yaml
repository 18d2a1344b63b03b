# Joint limits for humanoid-robot angles: `kcapture export --format robot-angles --robot-limits
# calibration/robot.yaml` and `kcapture run --out-robot HOST:PORT`. Radians and radians per second.
# The defaults are Pepper's joint ranges (Aldebaran/SoftBank documentation) with conservative speed
# limits, well below the motors' maxima (about 7-9 rad/s), so that capture noise cannot jerk the robot.
# The same values are built into kcapture (kcapture.export.robot.DEFAULT_LIMITS).
#
# For NAO, change these (NAO has no HipPitch; keep its range at 0):
#   HeadPitch [-0.6720, 0.5149]   LShoulderRoll [-0.3142, 1.3265]   LElbowRoll [-1.5446, -0.0349]
#   RShoulderRoll [-1.3265, 0.3142]   RElbowRoll [0.0349, 1.5446]   HipPitch [0.0, 0.0]
#
# Convention (robot torso frame: X forward, Y left, Z up): ShoulderPitch 0 = arm forward, +pi/2 = arm
# down; ShoulderRoll + = to the left; ElbowRoll bends negative on the left, positive on the right;
# HeadPitch and HipPitch positive = leaning forward. HeadYaw is always 0 (Kinect gives no head turn).
robot: pepper
up: [0.0, 1.0, 0.0]  # the world's vertical (the main sensor's +Y when it stands level), for HipPitch
joints:
  HeadYaw: {min: -2.0857, max: 2.0857, max_speed: 3.0}
  HeadPitch: {min: -0.7068, max: 0.6371, max_speed: 3.0}
  LShoulderPitch: {min: -2.0857, max: 2.0857, max_speed: 3.0}
  LShoulderRoll: {min: 0.0087, max: 1.5620, max_speed: 3.0}
  LElbowYaw: {min: -2.0857, max: 2.0857, max_speed: 3.0}
  LElbowRoll: {min: -1.5620, max: -0.0087, max_speed: 3.0}
  RShoulderPitch: {min: -2.0857, max: 2.0857, max_speed: 3.0}
  RShoulderRoll: {min: -1.5620, max: -0.0087, max_speed: 3.0}
  RElbowYaw: {min: -2.0857, max: 2.0857, max_speed: 3.0}
  RElbowRoll: {min: 0.0087, max: 1.5620, max_speed: 3.0}
  HipPitch: {min: -1.0385, max: 1.0385, max_speed: 1.0}
