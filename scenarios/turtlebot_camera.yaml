# A 640 x 480 camera as ROS's camera_calibration writes it (ost.yaml): ROS's pixel convention (cx = 319.5 is the
# image centre), a plumb_bob lens with k1 = -0.28 (a wide webcam's barrel distortion). turtlebot_v.toml reads it.
image_width: 640
image_height: 480
camera_name: turtlebot_camera
camera_matrix:
  rows: 3
  cols: 3
  data: [616.0, 0.0, 319.5, 0.0, 616.0, 239.5, 0.0, 0.0, 1.0]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.28, 0.07, 0.0002, -0.0003, 0.0]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
projection_matrix:
  rows: 3
  cols: 4
  data: [540.2, 0.0, 318.9, 0.0, 0.0, 552.7, 238.1, 0.0, 0.0, 0.0, 1.0, 0.0]
