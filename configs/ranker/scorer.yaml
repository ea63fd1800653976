# Keep the top rho of the candidates by the scorer of a stage=scorer model (docs/concepts.md).
name: scorer
