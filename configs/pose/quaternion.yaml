name: quaternion
translation_scale: 0.1
