name: mode
