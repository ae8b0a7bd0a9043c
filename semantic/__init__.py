"""The low-dimensional semantic space of econSG: the autoencoder [g, h], the latent field fitted on
the Gaussians, relevancy in latent space, and the text side (free text -> g(text)).
"""
