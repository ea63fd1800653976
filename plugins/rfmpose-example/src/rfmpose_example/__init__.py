"""An example rfmpose plugin: copy this folder to start your own."""
