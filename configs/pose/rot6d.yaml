name: rot6d
translation_scale: 0.1
