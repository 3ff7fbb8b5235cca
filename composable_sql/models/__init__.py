"""Networks and the policies built from them: the continuous energy-based policy (Q + amortized sampler) and the
discrete ones (softmax of Q).
"""
