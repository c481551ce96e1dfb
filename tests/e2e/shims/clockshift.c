/* LD_PRELOAD shim for tests: the system clock (CLOCK_REALTIME) of one process, shifted by
 * the number of nanoseconds written in the file $CLOCKSHIFT_FILE (re-read every 10 ms), so a
 * test can step a process's wall clock by +-1 s mid-run without changing this machine's
 * clock for everyone. CLOCK_MONOTONIC is untouched, as an NTP step leaves it.
 * (libfaketime 0.9.10 fakes the monotonic clock too, or breaks Python's sleep without it.)
 */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <stdio.h>
#include <stdlib.h>
#include <sys/time.h>
#include <time.h>

typedef int (*clock_gettime_fn)(clockid_t, struct timespec *);

static long long offset_ns = 0;
static long long next_read_ns = 0;

static clock_gettime_fn real_clock_gettime(void) {
    static clock_gettime_fn real = NULL;
    if (real == NULL) real = (clock_gettime_fn)dlsym(RTLD_NEXT, "clock_gettime");
    return real;
}

static long long shift(void) {
    struct timespec now;
    real_clock_gettime()(CLOCK_MONOTONIC, &now);
    long long mono = (long long)now.tv_sec * 1000000000LL + now.tv_nsec;
    if (mono >= next_read_ns) {
        next_read_ns = mono + 10000000LL;
        const char *path = getenv("CLOCKSHIFT_FILE");
        FILE *file = path ? fopen(path, "r") : NULL;
        if (file != NULL) {
            long long value;
            if (fscanf(file, "%lld", &value) == 1) offset_ns = value;
            fclose(file);
        }
    }
    return offset_ns;
}

int clock_gettime(clockid_t clock, struct timespec *tp) {
    int result = real_clock_gettime()(clock, tp);
    if (result == 0 && (clock == CLOCK_REALTIME || clock == CLOCK_REALTIME_COARSE)) {
        long long ns = (long long)tp->tv_sec * 1000000000LL + tp->tv_nsec + shift();
        tp->tv_sec = ns / 1000000000LL;
        tp->tv_nsec = ns % 1000000000LL;
    }
    return result;
}

int gettimeofday(struct timeval *tv, void *tz) {
    struct timespec ts;
    (void)tz;
    if (clock_gettime(CLOCK_REALTIME, &ts) != 0) return -1;
    if (tv != NULL) {
        tv->tv_sec = ts.tv_sec;
        tv->tv_usec = ts.tv_nsec / 1000;
    }
    return 0;
}

time_t time(time_t *out) {
    struct timespec ts;
    clock_gettime(CLOCK_REALTIME, &ts);
    if (out != NULL) *out = ts.tv_sec;
    return ts.tv_sec;
}
