/* mflc_err.h - error codes of the control core: errors are values (negative int), never globals. */
#ifndef MFLC_ERR_H
#define MFLC_ERR_H

/* Mark a function whose status must not be ignored (nanopb style): an ignored failure is a warning. */
#if defined(__GNUC__) || defined(__clang__)
#define MFLC_WARN_UNUSED __attribute__((warn_unused_result))
#else
#define MFLC_WARN_UNUSED
#endif

/* Status codes. 0 is success; every error is negative. The protocol may map these 1:1 onto its
 * error enum (protocol/schema.toml), so the numeric values are part of the contract: never renumber. */
enum mflc_err {
    MFLC_OK = 0,
    MFLC_ERR_CRC = -1,      /* CRC-32 of received bytes does not match the descriptor */
    MFLC_ERR_DIMS = -2,     /* dimensions (states, actions, kind, size) do not match the expected ones */
    MFLC_ERR_QFORMAT = -3,  /* fixed-point format (fractional bits) does not match */
    MFLC_ERR_HASH = -4,     /* discretisation hash does not match */
    MFLC_ERR_VERSION = -5,  /* version not newer than the active one */
    MFLC_ERR_RANGE = -6,    /* an index, offset or value is out of range */
    MFLC_ERR_STATE = -7,    /* operation not allowed in the current state (e.g. commit while incomplete) */
    MFLC_ERR_NOSPACE = -8,  /* capacity exhausted (storage, queue, compact table) */
    MFLC_ERR_ARG = -9,      /* invalid argument (NULL pointer, bad configuration) */
};

#endif /* MFLC_ERR_H */
