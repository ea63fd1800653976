name: midpoint
steps: ${sampling.steps}
