name: heun
steps: ${sampling.steps}
