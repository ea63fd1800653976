# @package _global_
# Stage 1 with the encoder frozen (rfmpose_example.recipes.FrozenEncoderFlow): every key of
# stage=fm, another stage name.
#   rfmpose fit stage=fm_head init_from=RUN/checkpoints/last.ckpt
defaults:
  - /stage/fm@_here_
stage:
  name: fm_head
