/*
 * pool_run -- the kernel's worker threads.
 *
 *     One query of a 7-DOF arm is ~30 pair searches of 1-50 us each: the calling
 *     thread starts on them at once, and the workers (threads - 1 of them, started on
 *     first use) take pairs from a shared counter as soon as they are awake. A late
 *     worker only takes fewer pairs, so waking one never delays a query. Workers spin
 *     for SPIN_S after a job (back-to-back queries find them awake), then sleep on a
 *     condition variable. One job at a time: a call that finds the pool busy (another
 *     Python thread's query) runs its tasks alone.
 *
 *     Safety of the job's context: a worker announces itself (active++), then re-reads
 *     the job state; only if the job it saw is still open does it read the task and its
 *     context. The caller closes the job, then waits for active == 0 before returning,
 *     so no worker ever reads a context that has gone out of scope.
 *
 *     Threads: CLEARANCE_KERNEL_THREADS (default 1: on this project's shared 2-core VM a
 *     second thread lost more to the other processes than it gained, README "Figures"),
 *     or set_threads(n). A forked child starts with no workers.
 */
#include "pool.h"

#include <pthread.h>
#include <stdatomic.h>
#include <stdlib.h>
#include <time.h>
#include <unistd.h>

#define MAX_THREADS 16
#define SPIN_S 200e-6

static pthread_mutex_t run_lock = PTHREAD_MUTEX_INITIALIZER; /* one job at a time */
static pthread_mutex_t mu = PTHREAD_MUTEX_INITIALIZER;
static pthread_cond_t cv = PTHREAD_COND_INITIALIZER;
static atomic_ullong state;  /* (job number << 1) | open */
static atomic_long next_i, done_n, active, sleepers;
static PoolTask job_task;
static void *job_ctx;
static Py_ssize_t job_n;
static int threads = -1;      /* wanted, including the caller; -1 = not read from the environment yet */
static int started;           /* workers running */

static double now_s(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return ts.tv_sec + 1e-9 * ts.tv_nsec;
}

static void work(unsigned long long s) {
    atomic_fetch_add(&active, 1);
    if (atomic_load(&state) == s) { /* still open: the task and context are valid until active drops */
        PoolTask task = job_task;
        void *ctx = job_ctx;
        Py_ssize_t n = job_n, i;
        while ((i = atomic_fetch_add(&next_i, 1)) < n) {
            task(ctx, i);
            atomic_fetch_add(&done_n, 1);
        }
    }
    atomic_fetch_sub(&active, 1);
}

static void *worker(void *arg) {
    (void)arg;
    unsigned long long seen = atomic_load(&state);
    for (;;) {
        double t0 = now_s();
        unsigned long long s;
        int polls = 0;
        while ((s = atomic_load(&state)) == seen || !(s & 1)) {
            if (s != seen) seen = s; /* a job closed before we saw it open */
            if ((++polls & 63) == 0 && now_s() - t0 > SPIN_S) {
                pthread_mutex_lock(&mu);
                atomic_fetch_add(&sleepers, 1);
                while ((s = atomic_load(&state)) == seen || !(s & 1)) {
                    seen = s;
                    pthread_cond_wait(&cv, &mu);
                }
                atomic_fetch_sub(&sleepers, 1);
                pthread_mutex_unlock(&mu);
                break;
            }
        }
        seen = s;
        work(s);
    }
    return NULL;
}

static void after_fork_child(void) {
    /* the workers did not survive the fork */
    pthread_mutex_init(&run_lock, NULL);
    pthread_mutex_init(&mu, NULL);
    pthread_cond_init(&cv, NULL);
    atomic_store(&state, 0);
    atomic_store(&active, 0);
    atomic_store(&sleepers, 0);
    started = 0;
}

static int wanted_threads(void) {
    if (threads < 0) {
        const char *e = getenv("CLEARANCE_KERNEL_THREADS");
        threads = e && *e ? atoi(e) : 1;
        if (threads < 1) threads = 1;
        if (threads > MAX_THREADS) threads = MAX_THREADS;
        static int hooked;
        if (!hooked) {
            pthread_atfork(NULL, NULL, after_fork_child);
            hooked = 1;
        }
    }
    return threads;
}

void pool_run(PoolTask task, void *ctx, Py_ssize_t n) {
    int want = wanted_threads();
    if (want <= 1 || n <= 1 || pthread_mutex_trylock(&run_lock) != 0) {
        for (Py_ssize_t i = 0; i < n; i++) task(ctx, i);
        return;
    }
    while (started < want - 1) {
        pthread_t th;
        pthread_attr_t at;
        pthread_attr_init(&at);
        pthread_attr_setdetachstate(&at, PTHREAD_CREATE_DETACHED);
        int rc = pthread_create(&th, &at, worker, NULL);
        pthread_attr_destroy(&at);
        if (rc != 0) break;
        started++;
    }
    if (started == 0) {
        pthread_mutex_unlock(&run_lock);
        for (Py_ssize_t i = 0; i < n; i++) task(ctx, i);
        return;
    }
    unsigned long long job = (atomic_load(&state) >> 1) + 1;
    job_task = task;
    job_ctx = ctx;
    job_n = n;
    atomic_store(&next_i, 0);
    atomic_store(&done_n, 0);
    unsigned long long s = (job << 1) | 1;
    atomic_store(&state, s);
    if (atomic_load(&sleepers) > 0) {
        pthread_mutex_lock(&mu);
        pthread_cond_broadcast(&cv);
        pthread_mutex_unlock(&mu);
    }
    Py_ssize_t i;
    while ((i = atomic_fetch_add(&next_i, 1)) < n) {
        task(ctx, i);
        atomic_fetch_add(&done_n, 1);
    }
    while (atomic_load(&done_n) < n) /* a worker finishing its last task */
        ;
    atomic_store(&state, job << 1); /* closed */
    while (atomic_load(&active) > 0)
        ;
    pthread_mutex_unlock(&run_lock);
}

const char set_threads_doc[] =
    "set_threads(n) -> None\n\n"
    "Threads the kernel uses for one query's pairs or one batch (the caller included;\n"
    "1 = the calling thread only). Default: CLEARANCE_KERNEL_THREADS, else 1.\n"
    "n = 1 leaves the pool unused; workers already\n"
    "started stay and join jobs while n > 1.";

PyObject *set_threads(PyObject *mod, PyObject *args) {
    int n;
    if (!PyArg_ParseTuple(args, "i:set_threads", &n)) return NULL;
    if (n < 1 || n > MAX_THREADS) {
        PyErr_Format(PyExc_ValueError, "set_threads: expected 1..%d, got %d", MAX_THREADS, n);
        return NULL;
    }
    wanted_threads();
    Py_BEGIN_ALLOW_THREADS
    pthread_mutex_lock(&run_lock); /* not while a job runs */
    threads = n;
    pthread_mutex_unlock(&run_lock);
    Py_END_ALLOW_THREADS
    Py_RETURN_NONE;
}

int pool_threads(void) { return wanted_threads(); }

PyObject *get_threads(PyObject *mod, PyObject *noargs) { return PyLong_FromLong(wanted_threads()); }
