"""The tasks behind ``rfmpose <task>``: each module has ``run(cfg) -> int`` (or ``main(opts)``)."""
