name: axis_angle
translation_scale: 0.1
