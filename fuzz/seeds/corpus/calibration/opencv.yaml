%YAML:1.0
---
image_width: 1440
image_height: 1080
K: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [636.6533, 0., 718.9655, 0., 636.8863, 538.6638, 0., 0., 1.]
D: !!opencv-matrix
   rows: 4
   cols: 1
   dt: d
   data: [0.0082426, -0.0038525, 0.0045159, -0.0014883]
