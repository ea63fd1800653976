"""Sampling: fixed-step ODE integrators for the flow."""
