name: markley
