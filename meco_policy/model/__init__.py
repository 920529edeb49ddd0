"""The model layer of MECo-WAM: everything that defines the network, and nothing about files, runs or commands.

In data-flow order:

    configuration_meco  MecoConfig (presets, ablation variants) and its sub-configs
    slots               token layout: the slots f0..fh, a0..ah, g0..gh and their token ranges
    mask                the expert-level attention mask, one function per rule of the paper
    mot                 mixture of transformers: per-expert weights, one joint masked attention
    read_schedule       decayed g0 read edge: p(s) and gamma_s ~ Bernoulli(p(s))
    flow_matching       interpolation, velocity target, time shift, Euler steps, noise
    language            instruction tokenizer and encoder
    tokenizer           frozen video tokenizer (conv autoencoder or pixel patches), patchify, its training
    geometry_teacher    frozen 4D teachers (simulator depth back-projection, optional VGGT)
    state_targets       privileged cube features of the state head
    losses              relational distillation (L_geo, L_tem) and the total loss
    network             WAMNetwork: embeddings, conditioning, the mixture of transformers, velocity heads
    modeling_meco       MecoWAM, the training graph with the 4D expert, and TrainBatch
    deployed            DeployedMecoWAM, the deployed graph without the 4D expert (cached prefill, Euler solve)
    traced_sampler      the deployed action sampler as one traced TorchScript graph

Modules here import only each other and `meco_policy.errors`.
"""
