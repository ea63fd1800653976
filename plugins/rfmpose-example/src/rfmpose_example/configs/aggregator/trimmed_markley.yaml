name: trimmed_markley
trim: 0.2
