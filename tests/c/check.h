/* check.h - minimal unit-test framework for the C tests: CHECK macros and a final "N passed, N failed". */
#ifndef MFLC_CHECK_H
#define MFLC_CHECK_H

#include <inttypes.h>
#include <stdio.h>
#include <stdlib.h>

/* Counters live in the test executable (one translation unit per test program). */
static unsigned check_passed_;
static unsigned check_failed_;

/* Record one check; print the failing expression and location. */
#define CHECK(cond)                                                                   \
    do {                                                                              \
        if (cond) {                                                                   \
            check_passed_++;                                                          \
        } else {                                                                      \
            check_failed_++;                                                          \
            fprintf(stderr, "%s:%d: CHECK failed: %s\n", __FILE__, __LINE__, #cond);  \
        }                                                                             \
    } while (0)

/* Check two integers are equal, printing both values on failure. */
#define CHECK_EQ(a, b)                                                                           \
    do {                                                                                         \
        long long check_a_ = (long long)(a), check_b_ = (long long)(b);                          \
        if (check_a_ == check_b_) {                                                              \
            check_passed_++;                                                                     \
        } else {                                                                                 \
            check_failed_++;                                                                     \
            fprintf(stderr, "%s:%d: CHECK_EQ failed: %s == %s (%lld != %lld)\n", __FILE__,       \
                    __LINE__, #a, #b, check_a_, check_b_);                                       \
        }                                                                                        \
    } while (0)

/* Check |a - b| <= tol for doubles (test code only). */
#define CHECK_NEAR(a, b, tol)                                                                    \
    do {                                                                                         \
        double check_a_ = (double)(a), check_b_ = (double)(b);                                   \
        double check_d_ = check_a_ - check_b_;                                                   \
        if (check_d_ < 0) check_d_ = -check_d_;                                                  \
        if (check_d_ <= (double)(tol)) {                                                         \
            check_passed_++;                                                                     \
        } else {                                                                                 \
            check_failed_++;                                                                     \
            fprintf(stderr, "%s:%d: CHECK_NEAR failed: %s ~ %s (%.9g vs %.9g, tol %.3g)\n",      \
                    __FILE__, __LINE__, #a, #b, check_a_, check_b_, (double)(tol));              \
        }                                                                                        \
    } while (0)

/* Run one test function, naming it on stderr when it fails. */
#define RUN_TEST(fn)                                                         \
    do {                                                                     \
        unsigned check_before_ = check_failed_;                              \
        fn();                                                                \
        if (check_failed_ != check_before_) fprintf(stderr, "FAILED: %s\n", #fn); \
    } while (0)

/* Print the final summary line and return the process exit status. */
#define CHECK_DONE()                                                      \
    (printf("%u passed, %u failed\n", check_passed_, check_failed_),     \
     check_failed_ == 0 ? EXIT_SUCCESS : EXIT_FAILURE)

#endif /* MFLC_CHECK_H */
