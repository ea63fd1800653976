name: box_fit
margin: 0.2   # relative widening of the predicted box sides before the fit
