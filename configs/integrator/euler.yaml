name: euler
steps: ${sampling.steps}
