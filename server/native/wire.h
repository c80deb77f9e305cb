/* The collision server's distance hot path: msgpack request -> poses -> pairs -> msgpack reply (see wire.c). */
#ifndef CLEARANCE_WIRE_H
#define CLEARANCE_WIRE_H
#include "tree.h"

extern PyTypeObject WirePlanType;
/* The request keys the hot path reads, the reply's keys and each pair's, in the order it writes them:
 * tests hold them to the message schema (proto/messages.py). */
extern const char *const WIRE_REQUEST_KEYS[];
extern const char *const WIRE_REPLY_KEYS[];
extern const char *const WIRE_PAIR_KEYS[];
PyObject *wire_keys(const char *const *keys);

#endif
