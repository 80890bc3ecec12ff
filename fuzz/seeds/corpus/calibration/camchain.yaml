cam0:
  camera_model: pinhole
  distortion_model: equidistant
  distortion_coeffs: [0.0082426, -0.0038525, 0.0045159, -0.0014883]
  intrinsics: [636.6533, 636.8863, 718.9655, 538.6638]
  resolution: [1440, 1080]
