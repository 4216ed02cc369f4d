"""The MCOP network, one module per paper component (backbone, deformable attention, SAFE, AAR,
DMPG, CAFI, head); `mcop.py` composes them into the encode / mask / fuse stages."""
